"""Momentum (EMA) copies of a module, as MoCo's key encoder and BYOL's target use them."""

from __future__ import annotations

import torch
from torch import nn


def ema_copy(module: nn.Module) -> nn.Module:
    """A frozen copy of ``module`` to serve as an EMA target / momentum key encoder."""
    import copy

    target = copy.deepcopy(module)
    target.requires_grad_(False)
    return target


@torch.no_grad()
def ema_update(target: nn.Module, online: nn.Module, momentum: float) -> None:
    """``target = momentum * target + (1 - momentum) * online`` for parameters; buffers (BatchNorm
    running statistics, counters) are copied, since averaging a counter or a variance estimate means
    nothing and the online ones are the current estimates."""
    for t, o in zip(target.parameters(), online.parameters(), strict=True):
        t.lerp_(o.detach(), 1.0 - momentum)
    for t, o in zip(target.buffers(), online.buffers(), strict=True):
        t.copy_(o)
