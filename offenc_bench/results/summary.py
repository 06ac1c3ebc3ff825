"""The summary rule of a run record: which episodes a run's leaderboard cell averages (the last
``LAST_WINDOW``, or a third of a short run's) and the per-episode metrics every table reports. The
record writes it, the report reads it: one rule in one place."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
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
