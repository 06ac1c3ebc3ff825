"""A convolutional GRU in plain torch: the aggregation network of DPC (Han et al. 2019).

A GRU whose gates are 2-D convolutions, so the hidden state is a feature map and every spatial position
keeps its own memory. This module is not a plugin; :mod:`offenc_bench_plugins.encoders.dpc` uses it.
"""

from __future__ import annotations

import torch
from torch import nn


class ConvGRUCell(nn.Module):
    """One ConvGRU step: ``x (B, C_in, H, W)``, ``h (B, C, H, W)`` -> new ``h (B, C, H, W)``.

    ``r = sigmoid(W_r * [x, h])``, ``u = sigmoid(W_u * [x, h])``, ``n = tanh(W_n * [x, r h])``,
    ``h' = (1 - u) h + u n``; ``*`` is a ``kernel_size`` convolution with "same" padding, so the hidden
    state stays in (-1, 1) and keeps the input's spatial size.
    """

    def __init__(self, input_channels: int, hidden_channels: int, kernel_size: int = 1) -> None:
        super().__init__()
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f"ConvGRU kernel_size must be a positive odd integer, got {kernel_size!r}")
        self.hidden_channels = hidden_channels
        pad = kernel_size // 2
        # reset and update gates share one conv (2C outputs): one call instead of two.
        self.gates = nn.Conv2d(
            input_channels + hidden_channels, 2 * hidden_channels, kernel_size, padding=pad
        )
        self.candidate = nn.Conv2d(
            input_channels + hidden_channels, hidden_channels, kernel_size, padding=pad
        )
        # Orthogonal weights keep the recurrent signal's scale; zero biases start both gates half open.
        nn.init.orthogonal_(self.gates.weight)
        nn.init.orthogonal_(self.candidate.weight)
        nn.init.zeros_(self.gates.bias)
        nn.init.zeros_(self.candidate.bias)

    def forward(self, x: torch.Tensor, h: torch.Tensor | None = None) -> torch.Tensor:
        if h is None:
            h = x.new_zeros(x.shape[0], self.hidden_channels, *x.shape[2:])
        reset, update = torch.sigmoid(self.gates(torch.cat([x, h], dim=1))).chunk(2, dim=1)
        new = torch.tanh(self.candidate(torch.cat([x, reset * h], dim=1)))
        return (1 - update) * h + update * new


class ConvGRU(nn.Module):
    """A single-layer ConvGRU run over a sequence ``(B, N, C_in, H, W)``; returns the last hidden state."""

    def __init__(self, input_channels: int, hidden_channels: int, kernel_size: int = 1) -> None:
        super().__init__()
        self.cell = ConvGRUCell(input_channels, hidden_channels, kernel_size)

    @property
    def hidden_channels(self) -> int:
        return self.cell.hidden_channels

    def forward(self, sequence: torch.Tensor, h: torch.Tensor | None = None) -> torch.Tensor:
        if sequence.dim() != 5 or sequence.shape[1] == 0:
            raise ValueError(
                f"ConvGRU expects a non-empty sequence (B, N>=1, C, H, W), got shape {tuple(sequence.shape)}"
            )
        state = self.cell(sequence[:, 0], h)
        for step in range(1, sequence.shape[1]):
            state = self.cell(sequence[:, step], state)
        return state

    def step(self, x: torch.Tensor, h: torch.Tensor | None = None) -> torch.Tensor:
        """One step on ``x (B, C_in, H, W)`` (used for DPC's roll-out on predicted features)."""
        return self.cell(x, h)
