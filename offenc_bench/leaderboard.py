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
from pathlib import Path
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


def _labelled(results: Iterable[Mapping[str, Any]]) -> list[tuple[str, str, Mapping[str, Any]]]:
    """(encoder label, head label, result): a name with several option sets in one suite gets its
    options in the label (``random[width=8]``), so different entries never share a row."""
    from offenc_bench.report.load import RunResult, label_runs

    runs = [RunResult(file=Path(str(r.get("run_id", ""))), data=dict(r)) for r in results]
    label_runs(runs)
    return [(run.encoder_label, run.head_label, run.data) for run in runs]


def _probe_r2(result: Mapping[str, Any]) -> float:
    """Mean held-out probe R^2 over the targets, of the tap the head reads (its recorded ``head_tap``)."""
    from offenc_bench.report.aggregate import probe_tap, probe_values

    return probe_values(result.get("probe")).get(probe_tap(result), float("nan"))


def _driving_score(result: Mapping[str, Any]) -> float:
    """Mean CARLA ``score_composed`` over the run's evaluation route records (NaN without records)."""
    records = result.get("records") or []
    return sum(r["scores"]["score_composed"] for r in records) / len(records) if records else float("nan")


def build_rows(results: Iterable[Mapping[str, Any]], window: int = LAST_WINDOW) -> list[Row]:
    """Group results by (suite, encoder entry, head entry) and take the median over seeds; best reward first."""
    groups: dict[tuple[str, str, str], list[Mapping[str, Any]]] = defaultdict(list)
    for encoder, head, result in _labelled(results):
        groups[(result["suite"], encoder, head)].append(result)
    rows = []
    for (suite, encoder, head), runs in groups.items():
        windows = [run_window(len(r["episodes"]), window) for r in runs]
        lasts = [last_window_means(r["episodes"], w) for r, w in zip(runs, windows, strict=True)]
        firsts = [first_window_means(r["episodes"], w) for r, w in zip(runs, windows, strict=True)]
        values = {m: median_over([last[m] for last in lasts]) for m in METRICS}
        values["driving_score"] = median_over([_driving_score(r) for r in runs])
        values["probe_r2"] = median_over([_probe_r2(r) for r in runs])
        rows.append(
            Row(
                suite=suite,
                encoder=encoder,
                head=head,
                seeds=sorted(r["seed"] for r in runs),
                episodes=min(len(r["episodes"]) for r in runs),
                first_reward=median_over([f["reward"] for f in firsts]),
                values=values,
            )
        )
    rows.sort(key=lambda r: (r.suite, -_sortable(r.values["reward"]), r.encoder, r.head))
    return rows


def _sortable(value: float) -> float:
    return -math.inf if math.isnan(value) else value


HEADER = ("suite", "encoder", "head", "seeds", "episodes", "reward (first)", "reward", "steps",
          "lane invasions", "collisions", "driving score", "probe R2")


def _number(value: float, digits: int) -> str:
    return "-" if math.isnan(value) else f"{value:.{digits}f}"


def row_cells(row: Row) -> list[str]:
    v = row.values
    return [
        row.suite, row.encoder, row.head, str(len(row.seeds)), str(row.episodes),
        f"{row.first_reward:.2f}", f"{v['reward']:.2f}", f"{v['steps']:.1f}",
        f"{v['lane_invasions']:.2f}", f"{v['collisions']:.2f}",
        _number(v.get("driving_score", math.nan), 2), _number(v.get("probe_r2", math.nan), 3),
    ]


def rule_text(window: int = LAST_WINDOW) -> str:
    return (
        f"Each run: mean over its last {window} training episodes (a third of its episodes if it has fewer "
        f"than {3 * window}); `reward (first)`: the same over its first episodes; `driving score`: the "
        "mean CARLA score_composed of its evaluation routes (final policy); `probe R2`: the held-out "
        "linear-probe R^2 of the features its head reads, mean over targets. Each row: median over "
        "seeds. Sorted by reward, best first."
    )


def to_markdown(rows: list[Row], window: int = LAST_WINDOW) -> str:
    lines = ["# Leaderboard", "", rule_text(window), "", "| " + " | ".join(HEADER) + " |",
             "|" + "|".join("---" for _ in HEADER) + "|"]
    lines += ["| " + " | ".join(row_cells(row)) + " |" for row in rows]
    return "\n".join(lines) + "\n"
