"""Shared test setup: headless rendering, quiet GitPython, and the CPU thread count CI has."""

import os

import pytest
import torch

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")


@pytest.fixture(scope="module")
def one_torch_thread():
    """Run a module's tests on one torch thread: tiny, dispatch-bound models are as fast on one thread
    when the machine is idle and many times faster when its two cores are shared (OpenMP spin-waits)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
