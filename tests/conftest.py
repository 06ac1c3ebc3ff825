"""Shared test setup: headless rendering, quiet GitPython, and the CPU thread count CI has."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
