"""``offenc-bench`` as a real child process, for the tests that kill or time one: the environment every such
process gets (offscreen pygame, quiet GitPython, one torch thread so it does not fight the test for the
cores) and the command line."""

from __future__ import annotations

import os
import sys


def cli_env(**extra: str) -> dict[str, str]:
    """The test's environment now, with what every child process needs (and ``extra``)."""
    return {**os.environ, "SDL_VIDEODRIVER": "offscreen", "GIT_PYTHON_REFRESH": "quiet", "OMP_NUM_THREADS": "1",
            **extra}


def cli_command(*args: str) -> list[str]:
    """``python -m offenc_bench ARGS`` with this interpreter."""
    return [sys.executable, "-m", "offenc_bench", *args]
