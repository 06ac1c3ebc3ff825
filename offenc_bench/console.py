"""The console every command writes its messages and progress through.

In a terminal it is rich's usual console: the terminal's width, live progress bars. Piped into a log
file (CI, SLURM, ``nohup``) rich would take 80 columns, cut each progress line short with an ellipsis
and wrap long messages; there the lines are written whole instead.
"""

from __future__ import annotations

from rich.console import Console

#: The width of a console that writes into a file or pipe: wide enough that no line of ours is cut.
LOG_WIDTH = 400


def log_console(stderr: bool = True) -> Console:
    """A console on stderr (or stdout) whose lines are whole: soft-wrapped messages, and, when the stream
    is not a terminal, :data:`LOG_WIDTH` columns for progress lines and tables."""
    terminal = Console(stderr=stderr).is_terminal
    return Console(stderr=stderr, soft_wrap=True, width=None if terminal else LOG_WIDTH)
