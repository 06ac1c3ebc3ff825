"""The shipped quick suite, run exactly as the README's first command runs it: does the state control learn?"""

from __future__ import annotations

from pathlib import Path

import pytest

from offenc_bench.cli import main
from offenc_bench.report.stats import first_window_means, last_window_means, run_window
from offenc_bench.results.document import find_results, load_result

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.long_pole  # the other workers yield the CPU to it (tests/conftest.py)
@pytest.mark.slow(minutes=7)  # on one of CI's two cores, beside the other workers
def test_quick_suite_learns_within_its_budget(tmp_path):
    assert main(["run", str(REPO / "suites" / "quick.yaml"), "--out", str(tmp_path)]) == 0
    results = [load_result(p) for p in find_results(tmp_path)]
    assert {(r["encoder"], r["head"]) for r in results} == {("random", "avg2d_s"), ("vae", "avg2d_s"),
                                                            ("state", "fc_s")}
    assert all(r["env_steps"] >= 25600 for r in results)
    # the VAE was pretrained by this run, on the corpus the suite renders, and both encoders were probed
    assert len(list((tmp_path / "checkpoints").glob("vae-*.pt"))) == 1
    assert (REPO / "suites" / "data" / "corpus-quick" / "corpus.json").is_file()
    for result in (r for r in results if r["encoder"] != "state"):  # the state control has no probe
        # 256 training clips drawn from the corpus' 66 training videos; every one of its 21 held-out videos
        assert result["probe"]["videos"] == {"train": 64, "val": 21}
        assert set(result["probe"]["r2"]) == {"fmap"}  # the tap avg2d_s reads
        # supervised_steps: 0, no supervised row; the untrained backbone's feature diagnostics
        assert set(result["probe"]["references"]) == {"pixels", "untrained"}
        assert set(result["probe"]["diagnostics"]) == {"fmap", "proj"}
    # The state control learns within the budget: its last window of episodes (a third of them, at most
    # 100) is far better than its first (at 48 px on the AMD EPYC machine of 2026-12-24: -32.0 -> -15.3
    # reward and 301 steps per episode at the end on one torch thread, as here; -32.1 -> -18.1 on two).
    # The pixel rows are one seed each at a budget where they are early in learning, and whether one
    # improves depends on the path a CPU type's float rounding sends it down (random at 48 px and width 8:
    # -35.2 -> -31.3 on the AMD EPYC machine of 2026-12-24), so the test asks it of the control only, and
    # that the control ends above the floor that `random` marks.
    windows = {}
    for result in results:
        episodes = result["episodes"]
        window = run_window(len(episodes))
        windows[result["encoder"]] = (first_window_means(episodes, window), last_window_means(episodes, window))
    first, last = windows["state"]
    assert last["reward"] > first["reward"] + 10.0
    assert last["steps"] > 200
    assert last["reward"] > windows["random"][1]["reward"] + 5.0
    # one table: the report's, printed by run and copied to OUT/leaderboard.md
    table = (tmp_path / "leaderboard.md").read_text()
    assert table == (tmp_path / "report" / "leaderboard.md").read_text()
    assert all(f"| {row} |" in table for row in ("random | avg2d_s", "vae | avg2d_s", "state (control) | fc_s"))
