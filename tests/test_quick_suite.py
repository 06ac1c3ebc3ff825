"""The shipped quick suite, run exactly as the README's first command runs it: does the agent learn?"""

from __future__ import annotations

from pathlib import Path

import pytest

from offenc_bench.cli import main
from offenc_bench.leaderboard import build_rows
from offenc_bench.results import find_results, load_result

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_quick_suite_learns_within_its_budget(tmp_path):
    assert main(["run", str(REPO / "suites" / "quick.yaml"), "--out", str(tmp_path)]) == 0
    results = [load_result(p) for p in find_results(tmp_path)]
    assert {(r["encoder"], r["head"]) for r in results} == {("random", "avg2d_s"), ("random", "avg1d_s")}
    assert all(r["env_steps"] >= 25600 for r in results)
    rows = {row.head: row for row in build_rows(results)}
    # The spatial head learns to keep its lane: its last third of episodes is clearly better than its
    # first (measured: -33 -> -21 reward, 44 -> 259 steps per episode).
    best = rows["avg2d_s"]
    assert best.values["reward"] > best.first_reward + 5.0
    assert best.values["steps"] > 100
    assert (tmp_path / "leaderboard.md").read_text().count("| quick | random |") == 2
