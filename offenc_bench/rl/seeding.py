"""Seeding for RL runs: one run seed fixes Python, NumPy, torch and every environment.

rsl-rl seeds nothing itself, so the algorithm calls :func:`seed_everything` before it builds networks and
resets env ``i`` once with :func:`env_seed` (later resets continue the env's own generator).
"""

from __future__ import annotations

import random

import numpy as np
import torch

#: Env seeds are ``run_seed * ENV_SEED_STRIDE + index``, so runs with different seeds never share env seeds
#: while fewer than this many envs run in parallel.
ENV_SEED_STRIDE = 1000


def seed_everything(seed: int) -> None:
    """Seed Python's ``random``, NumPy's global generator and torch (CPU and, if present, CUDA)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)  # also seeds every CUDA device


def env_seed(run_seed: int, index: int) -> int:
    """The ``reset(seed=...)`` of env ``index`` in a run seeded with ``run_seed``."""
    if not 0 <= index < ENV_SEED_STRIDE:
        raise ValueError(f"env index {index} out of range [0, {ENV_SEED_STRIDE})")
    return run_seed * ENV_SEED_STRIDE + index
