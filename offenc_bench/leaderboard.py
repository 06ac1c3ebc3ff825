"""The leaderboard table: one row per encoder x head, aggregated over seeds.

Rule (written into every table): per run, the mean of the last ``LAST_WINDOW`` training episodes of
each metric (a third of them for runs shorter than three windows); per row, the median of those over
seeds. ``first`` is the same over the first episodes, so a reader sees how much each entry learned.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from offenc_bench.stats import (
    LAST_WINDOW,
    METRICS,
    first_window_means,
    last_window_means,
    median_over,
    run_window,
)


@dataclass(frozen=True)
class Row:
    suite: str
    encoder: str
    head: str
    seeds: list[int]
    episodes: int
    first_reward: float
    values: dict[str, float]


def build_rows(results: Iterable[Mapping[str, Any]], window: int = LAST_WINDOW) -> list[Row]:
    """Group results by (suite, encoder, head) and take the median over seeds; best reward first."""
    groups: dict[tuple[str, str, str], list[Mapping[str, Any]]] = defaultdict(list)
    for result in results:
        groups[(result["suite"], result["encoder"], result["head"])].append(result)
    rows = []
    for (suite, encoder, head), runs in groups.items():
        windows = [run_window(len(r["episodes"]), window) for r in runs]
        lasts = [last_window_means(r["episodes"], w) for r, w in zip(runs, windows, strict=True)]
        firsts = [first_window_means(r["episodes"], w) for r, w in zip(runs, windows, strict=True)]
        rows.append(
            Row(
                suite=suite,
                encoder=encoder,
                head=head,
                seeds=sorted(r["seed"] for r in runs),
                episodes=min(len(r["episodes"]) for r in runs),
                first_reward=median_over([f["reward"] for f in firsts]),
                values={m: median_over([last[m] for last in lasts]) for m in METRICS},
            )
        )
    rows.sort(key=lambda r: (r.suite, -_sortable(r.values["reward"]), r.encoder, r.head))
    return rows


def _sortable(value: float) -> float:
    return -math.inf if math.isnan(value) else value


HEADER = ("suite", "encoder", "head", "seeds", "episodes", "reward (first)", "reward", "steps",
          "lane invasions", "collisions")


def row_cells(row: Row) -> list[str]:
    v = row.values
    return [
        row.suite, row.encoder, row.head, str(len(row.seeds)), str(row.episodes),
        f"{row.first_reward:.2f}", f"{v['reward']:.2f}", f"{v['steps']:.1f}",
        f"{v['lane_invasions']:.2f}", f"{v['collisions']:.2f}",
    ]


def rule_text(window: int = LAST_WINDOW) -> str:
    return (
        f"Each run: mean over its last {window} training episodes (a third of its episodes if it has fewer "
        f"than {3 * window}); `reward (first)`: the same over its first episodes. Each row: median over "
        "seeds. Sorted by reward, best first."
    )


def to_markdown(rows: list[Row], window: int = LAST_WINDOW) -> str:
    lines = ["# Leaderboard", "", rule_text(window), "", "| " + " | ".join(HEADER) + " |",
             "|" + "|".join("---" for _ in HEADER) + "|"]
    lines += ["| " + " | ".join(row_cells(row)) + " |" for row in rows]
    return "\n".join(lines) + "\n"
