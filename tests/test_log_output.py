"""Output a user reads in a log: piped into a file, progress lines and messages come out whole (rich would
cut them at 80 columns), and the probe's ridge warnings are one line per encoder."""

from __future__ import annotations

import io

from offenc_bench.console import LOG_WIDTH, log_console
from offenc_bench.run.execution.suite_runner import _progress


def test_a_progress_line_in_a_log_is_written_whole():
    console = log_console()  # pytest's stderr is not a terminal: a log
    assert console.width == LOG_WIDTH and not console.is_terminal
    console.file = io.StringIO()
    label = "[2/3] random-avg2d_s-s0-a7ae250c1d (a run id long enough to be cut at 80 columns)"
    with _progress(console) as progress:
        task = progress.add_task(label, total=6400, unit="env steps", reward="-34.56", rate="107 env steps/s")
        progress.update(task, completed=6400)
    printed = console.file.getvalue()
    assert label in printed and "mean reward (last 10) -34.56" in printed and "107 env steps/s" in printed
    assert "…" not in printed
    assert len(printed.strip().splitlines()) == 1  # one line, not wrapped


def test_a_long_message_in_a_log_is_one_line():
    console = log_console()
    console.file = io.StringIO()
    message = "corpus: rendering the suite's corpus: " + "x" * 300
    console.print(message, highlight=False)
    assert console.file.getvalue() == message + "\n"


def test_a_log_gets_a_whole_progress_line_while_a_bar_would_show_nothing(monkeypatch):
    from offenc_bench.console import LogTicker

    console = log_console()
    console.file = io.StringIO()
    tick = LogTicker(console, every_s=0.0)
    with _progress(console) as progress:
        progress.add_task("[1/1] run", total=10, unit="env steps", reward="-", rate="")
        tick("[1/1] run: 5/10 env steps, mean reward (last 10) -3.00, 99 env steps/s")
        assert console.file.getvalue() == "[1/1] run: 5/10 env steps, mean reward (last 10) -3.00, 99 env steps/s\n"
    quiet = LogTicker(console, every_s=3600.0)  # at most one line an hour: none yet
    quiet("not yet")
    assert "not yet" not in console.file.getvalue()
    monkeypatch.setattr(type(console), "is_terminal", property(lambda self: True))
    LogTicker(console, every_s=0.0)("a terminal's bar is live: no line")
    assert "no line" not in console.file.getvalue()
