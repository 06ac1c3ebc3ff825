"""The per-run windows behind the report's paper view, checked against hand-computed values (the table's
median over seeds, its sorting and its option labels: tests/test_report.py, tests/test_submit.py)."""

import math

from offenc_bench.report.stats import (
    first_window_means,
    last_window_means,
    median_over,
    moving_average,
    run_window,
)


def episodes(rewards):
    return [{"episode": i, "route_id": "31", "reward": r, "steps": 400, "lane_invasions": -r / 2, "collisions": 0}
            for i, r in enumerate(rewards)]


def test_last_window_mean_uses_only_the_tail():
    means = last_window_means(episodes([-10.0] * 5 + [-2.0] * 3), window=3)
    assert means["reward"] == -2.0 and means["lane_invasions"] == 1.0 and means["episodes"] == 3
    assert math.isnan(last_window_means([])["reward"])


def test_moving_average_is_trailing():
    assert moving_average([1.0, 3.0, 5.0, 7.0], window=2) == [1.0, 2.0, 4.0, 6.0]


def test_median_over_seeds():
    assert median_over([3.0, -1.0, 10.0]) == 3.0 and median_over([1.0, 2.0]) == 1.5


def test_short_runs_use_non_overlapping_thirds():
    assert run_window(1800) == 100 and run_window(300) == 100 and run_window(150) == 50 and run_window(2) == 1
    run = episodes([-30.0] * 50 + [-20.0] * 50 + [-10.0] * 50)
    window = run_window(len(run))
    assert (first_window_means(run, window)["reward"], last_window_means(run, window)["reward"]) == (-30.0, -10.0)
