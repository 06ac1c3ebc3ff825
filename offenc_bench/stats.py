"""Statistics over episode curves and seeds: the rules tables are built with.

The paper reports the median over seeds of a 100-episode moving average; the leaderboard cell for a run
is the mean of its last ``LAST_WINDOW`` training episodes, and a table row is the median of those over
seeds. A run shorter than three windows (a CPU smoke run) uses a third of its episodes instead, so its
"first" and "last" windows never overlap and learning shows as a difference between them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from statistics import median
from typing import Any

#: Episodes averaged at the end of a run for its leaderboard cell (the paper's smoothing window).
LAST_WINDOW = 100

#: The per-episode metrics every table reports.
METRICS = ("reward", "steps", "lane_invasions", "collisions")


def run_window(episodes: int, window: int = LAST_WINDOW) -> int:
    """Episodes averaged for a run with ``episodes`` episodes: ``window``, or a third of them if fewer."""
    return max(1, min(window, episodes // 3))


def last_window_means(episodes: Sequence[Mapping[str, Any]], window: int = LAST_WINDOW) -> dict[str, float]:
    """Mean of each metric over the last ``window`` episodes (all of them if fewer); NaN when none."""
    tail = list(episodes)[-window:]
    if not tail:
        return {metric: float("nan") for metric in METRICS} | {"episodes": 0}
    means = {metric: sum(float(e[metric]) for e in tail) / len(tail) for metric in METRICS}
    return means | {"episodes": len(tail)}


def first_window_means(episodes: Sequence[Mapping[str, Any]], window: int = LAST_WINDOW) -> dict[str, float]:
    """Mean of each metric over the first ``window`` episodes (the learning-progress baseline)."""
    return last_window_means(list(episodes)[:window], window)


def moving_average(values: Sequence[float], window: int = LAST_WINDOW) -> list[float]:
    """Trailing moving average; the first points average over what exists so far."""
    out, total = [], 0.0
    for i, value in enumerate(values):
        total += value
        if i >= window:
            total -= values[i - window]
        out.append(total / min(i + 1, window))
    return out


def median_over(values: Sequence[float]) -> float:
    """Median, NaN for an empty sequence."""
    return float(median(values)) if values else float("nan")
