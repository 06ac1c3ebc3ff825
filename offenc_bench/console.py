"""The console every command writes its messages and progress through.

In a terminal it is rich's usual console: the terminal's width, live progress bars. Piped into a log
file (CI, SLURM, ``nohup``) rich would take 80 columns, cut each progress line short with an ellipsis
and wrap long messages; there the lines are written whole instead.
"""

from __future__ import annotations

import time

from rich.console import Console

#: The width of a console that writes into a file or pipe: wide enough that no line of ours is cut.
LOG_WIDTH = 400


def log_console(stderr: bool = True) -> Console:
    """A console on stderr (or stdout) whose lines are whole: soft-wrapped messages, and, when the stream
    is not a terminal, :data:`LOG_WIDTH` columns for progress lines and tables."""
    terminal = Console(stderr=stderr).is_terminal
    return Console(stderr=stderr, soft_wrap=True, width=None if terminal else LOG_WIDTH)


#: Seconds between the progress lines a log gets (in a terminal the bars redraw instead).
LOG_EVERY_S = 60.0


class LogTicker:
    """Progress lines for a log: rich's bars show nothing in a file or pipe until they end, so where the
    console is not a terminal this prints a whole line at most every ``every_s`` seconds (nothing in a
    terminal, where the bar is live)."""

    def __init__(self, console: Console, every_s: float = LOG_EVERY_S) -> None:
        self.console, self.every_s = console, every_s
        self.last = time.monotonic()

    def __call__(self, text: str) -> None:
        if self.console.is_terminal:
            return
        now = time.monotonic()
        if now - self.last >= self.every_s:
            self.last = now
            self.console.print(text, highlight=False, markup=False)
