"""What a pretraining shows and keeps of its progress: :class:`History` (the loss columns per step,
written as ``*.losses.csv`` and ``*.losses.png``) and the progress bar (a whole line a minute when the
output is a log)."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console

from offenc_bench.console import LogTicker, log_console
from offenc_bench.pretrain.checkpoints import write_bytes_atomic

#: ``on_step(steps_done, total_steps, smoothed_loss, clips_per_s)``, after every optimizer step (the Ray
#: executor's progress display uses it where no progress bar can be drawn).
StepCallback = Callable[[int, int, float, float], None]


class History:
    """Per-step loss, learning rate, elapsed time and the objective's named numbers (weights_only safe)."""

    BASE = ("step", "loss", "lr", "time_s")

    def __init__(self, columns: Mapping[str, list[float]] | None = None) -> None:
        self.columns: dict[str, list[float]] = {k: list(v) for k, v in (columns or {}).items()}
        for key in self.BASE:
            self.columns.setdefault(key, [])

    def __len__(self) -> int:
        return len(self.columns["step"])

    def append(self, step: int, loss: float, lr: float, time_s: float, metrics: Mapping[str, float]) -> None:
        n = len(self)
        row = {"step": float(step), "loss": loss, "lr": lr, "time_s": time_s, **metrics}
        for key, value in row.items():
            # a metric first seen now is NaN for the earlier steps, so all columns stay aligned
            self.columns.setdefault(key, [math.nan] * n).append(float(value))
        for key, values in self.columns.items():
            if len(values) == n:
                values.append(math.nan)

    def losses(self) -> list[float]:
        return list(self.columns["loss"])

    def write_csv(self, path: Path) -> None:
        from offenc_bench.results.layout import write_atomic

        names = list(self.columns)
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(names)
        for i in range(len(self)):
            row = []
            for name in names:
                value = self.columns[name][i]
                row.append(int(value) if name == "step" else ("" if math.isnan(value) else repr(value)))
            writer.writerow(row)
        write_atomic(path, buffer.getvalue())

    def write_png(self, path: Path, title: str) -> None:
        """Loss (raw and a moving average), each logged number, and the learning rate, one panel each."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        steps = np.asarray(self.columns["step"])
        panels = ["loss", *[k for k in self.columns if k not in self.BASE], "lr"]
        fig = Figure(figsize=(7, 2.2 * len(panels)), constrained_layout=True)
        FigureCanvasAgg(fig)
        axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
        window = max(1, len(self) // 50)
        for ax, name in zip(axes, panels, strict=True):
            values = np.asarray(self.columns[name], dtype=float)
            ax.plot(steps, values, lw=0.6, alpha=0.4 if window > 1 and name != "lr" else 1.0, color="C0")
            if window > 1 and name != "lr" and len(values) >= window:
                smooth = np.convolve(np.nan_to_num(values), np.ones(window) / window, mode="valid")
                ax.plot(steps[window - 1:], smooth, lw=1.4, color="C1", label=f"mean of {window}")
                ax.legend(loc="upper right", fontsize=7)
            ax.set_ylabel(name)
            ax.grid(alpha=0.3)
        axes[0].set_title(title, fontsize=9)
        axes[-1].set_xlabel("step")
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", dpi=100)
        write_bytes_atomic(path, buffer.getvalue())


class ProgressBar:
    """The rich progress bar: step M/N, smoothed loss, clips/s, elapsed and remaining time."""

    def __init__(self, label: str, total: int, done: int, console: Console | None, enabled: bool,
                 on_step: StepCallback | None = None) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.progress = Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
            TextColumn("loss {task.fields[loss]}"), TextColumn("{task.fields[rate]} clips/s"),
            TimeElapsedColumn(), TimeRemainingColumn(),
            console=console or log_console(), disable=not enabled,
        )
        self.task = self.progress.add_task(label, total=total, completed=done, loss="-", rate="-")
        self.label = label
        self.tick = LogTicker(self.progress.console) if enabled else None
        self.loss: float | None = None
        self.rate: float | None = None
        self.total, self.done, self.on_step = total, done, on_step

    def __enter__(self) -> ProgressBar:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.progress.__exit__(*exc)

    def step(self, loss: float, clips: int, seconds: float) -> None:
        # exponential averages: the raw per-step numbers jump too much to read
        self.loss = loss if self.loss is None else 0.9 * self.loss + 0.1 * loss
        rate = clips / max(seconds, 1e-9)
        self.rate = rate if self.rate is None else 0.9 * self.rate + 0.1 * rate
        self.progress.update(self.task, advance=1, loss=f"{self.loss:.4f}", rate=f"{self.rate:.1f}")
        self.done += 1
        if self.tick is not None:
            self.tick(f"{self.label}: step {self.done:,}/{self.total:,}, loss {self.loss:.4f}, {self.rate:.1f} clips/s")
        if self.on_step is not None:
            self.on_step(self.done, self.total, self.loss, self.rate)
