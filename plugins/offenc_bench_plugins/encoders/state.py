"""The ``state`` control: no encoder at all, the env's privileged ground truth instead of pixels.

Pixel-RL benchmarks put a state-based agent beside the pixel entries (DMControl's "states" rows): it says
what the training budget allows when perception is solved. Here that agent is PPO with the ``fc_s`` or
``fc_xl`` actor and critic (the FC layers of the ``_s``/``_xl`` heads) on ``info["driving_state"]``, the
vector every env of ours hands out (:data:`offenc_bench.contracts.STATE_KEYS`: lateral offset, heading
error, curvature ahead, gap ahead, speed), through the same adapter, episodes, reward and evaluation as
every other row. Suites name it under ``controls:``, so tables mark it as a control and never rank it.

The module below only rescales the vector to about unit range (fixed constants, not statistics of any run,
so every seed and suite sees the same numbers): a half lane, a tenth of a radian, the curvature of a 100 m
radius, the gap's cap, a 10 m/s speed.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from offenc_bench import EncoderSpec, hookimpl
from offenc_bench.plugin_utils import STATE_GAP_CAP, STATE_KEYS

#: What one unit of each ``driving_state`` entry is divided by, in the order of ``STATE_KEYS``.
SCALES: dict[str, float] = {
    "lateral_offset": 1.75,  # m: half a 3.5 m lane
    "heading_error": 0.1,  # rad
    "curvature_ahead": 0.01,  # 1/m: a 100 m radius
    "gap_ahead": STATE_GAP_CAP,  # m: 1 = nobody ahead
    "speed": 10.0,  # m/s
}


class StateScaler(nn.Module):
    """``state (B, len(STATE_KEYS))`` -> ``{"state": state / SCALES}``; no parameters to train."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("scale", torch.tensor([SCALES[k] for k in STATE_KEYS], dtype=torch.float32))

    def forward(self, state: torch.Tensor) -> dict[str, torch.Tensor]:
        if state.dim() != 2 or state.shape[1] != len(STATE_KEYS):
            raise ValueError(f"the state control takes driving_state vectors (B, {len(STATE_KEYS)}) "
                             f"({', '.join(STATE_KEYS)}), got shape {tuple(state.shape)}")
        return {"state": state.float() / self.scale}


def build(**options: Any) -> nn.Module:
    """The scaler; the ``state`` control has no options."""
    if options:
        raise ValueError(f"the state control takes no options, got {sorted(options)}")
    return StateScaler()


@hookimpl
def register_encoders(register):
    register(
        EncoderSpec(
            name="state",
            build=build,
            description="control: the env's ground truth (lane offset, heading, curvature, gap, speed), no pixels",
            observation="state",
        )
    )
