"""What the encoder reads of an env, one adapter per kind of observation (:data:`~offenc_bench.contracts.OBSERVATIONS`):

- :class:`FrameObservations` (``"frames"``): each env's RGB frame, stacked into 4-frame clips
  ``(N, 3, 4, H, W)`` uint8, oldest first (after a reset: the first frame 4 times), scaled to [0, 1] for
  the encoder;
- :class:`StateObservations` (``"state"``, the ``state`` control): each env's ``info["driving_state"]``,
  one float32 vector per env and no stack.

The vector env (:mod:`offenc_bench.rl.vecenv`) asks its adapter every question that depends on the kind,
so the stepping strategies (:mod:`offenc_bench.rl.stepping`) never do.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from offenc_bench.contracts import CLIP_FRAMES, OBSERVATIONS


class FrameObservations:
    """RGB frames, 4 to a clip."""

    kind = "frames"

    def __init__(self, device: torch.device) -> None:
        self.device = device

    def seen(self, frame: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """What the encoder reads of one env's step or reset."""
        return frame

    def to_tensor(self, frames: Sequence[np.ndarray]) -> torch.Tensor:
        """``N`` frames ``(H, W, 3)`` uint8 -> ``(N, 3, H, W)`` uint8 on the device."""
        batch = np.stack(frames)
        if batch.dtype != np.uint8 or batch.ndim != 4 or batch.shape[-1] != 3:
            raise ValueError(
                f"env observations must be RGB uint8 frames (H, W, 3); got {batch.dtype} {batch.shape[1:]}"
            )
        return torch.from_numpy(batch).to(self.device).permute(0, 3, 1, 2)

    def first_stack(self, first: torch.Tensor) -> torch.Tensor:
        """The clips right after a reset: each env's first frame 4 times."""
        return first.unsqueeze(2).repeat(1, 1, CLIP_FRAMES, 1, 1)

    def push(self, stack: torch.Tensor, new: torch.Tensor, terminated: np.ndarray,
             truncated: np.ndarray) -> torch.Tensor:
        """The clips after this step: each shifted by the new frame, or a new episode's first frame 4x."""
        done = torch.from_numpy(terminated | truncated).to(self.device)
        # Out-of-place ops only: the previous observation (rsl-rl still holds it) stays intact, and no
        # in-place write touches a tensor that was created under inference mode.
        shifted = torch.cat((stack[:, :, 1:], new.unsqueeze(2)), dim=2)
        restarted = new.unsqueeze(2).expand_as(shifted)  # a new episode starts from its first frame, 4 times
        return torch.where(done.view(-1, 1, 1, 1, 1), restarted, shifted)

    def encoder_input(self, stack: torch.Tensor) -> torch.Tensor:
        """The clips as the encoder contract takes them: float in [0, 1]."""
        return stack.float().div_(255.0)


class StateObservations:
    """The env's ground-truth driving state, one vector per env."""

    kind = "state"

    def __init__(self, device: torch.device) -> None:
        self.device = device

    def seen(self, frame: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """``info["driving_state"]`` of one env's step or reset."""
        state = info.get("driving_state") if isinstance(info, dict) else None
        if state is None:
            raise ValueError("the env's info has no 'driving_state', which the state control reads; an env "
                             "gives it at reset and every step (see offenc_bench.contracts.STATE_KEYS)")
        return np.asarray(state, dtype=np.float32)

    def to_tensor(self, frames: Sequence[np.ndarray]) -> torch.Tensor:
        """``N`` state vectors -> ``(N, D)`` float32 on the device."""
        batch = np.stack(frames)
        if batch.ndim != 2 or not np.isfinite(batch).all():
            raise ValueError(f"driving_state must be a finite float vector per env; got shape {batch.shape[1:]}")
        return torch.from_numpy(batch).to(self.device)

    def first_stack(self, first: torch.Tensor) -> torch.Tensor:
        return first

    def push(self, stack: torch.Tensor, new: torch.Tensor, terminated: np.ndarray,
             truncated: np.ndarray) -> torch.Tensor:
        return new  # no history: the state is the whole observation

    def encoder_input(self, stack: torch.Tensor) -> torch.Tensor:
        return stack


Observations = FrameObservations | StateObservations


def observations_for(kind: str, device: torch.device) -> Observations:
    """The adapter of ``kind`` (``"frames"`` or ``"state"``)."""
    if kind not in OBSERVATIONS:
        raise ValueError(f"observation must be one of {', '.join(OBSERVATIONS)}, got {kind!r}")
    return FrameObservations(device) if kind == "frames" else StateObservations(device)
