"""The report's statistics against known values: IQM, stratified bootstrap coverage, probability of
improvement, episodes to a threshold and the paper's median of moving averages."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.stats

from offenc_bench.report.stats import (
    _greater_fraction,
    best_smoothed,
    episodes_to_threshold,
    iqm,
    median_curve,
    median_curve_over_steps,
    median_of,
    median_over,
    moving_average,
    probability_of_improvement,
    stratified_bootstrap_ci,
)


def test_iqm_is_the_25_percent_trimmed_mean_on_a_skewed_array():
    # An asymmetric oracle: the median (1.5), a 20% trim (10.5) and the mean (132.875) all differ from it.
    values = [0.0, 1000.0, 0.0, 2.0, 50.0, 0.0, 10.0, 1.0]  # sorted: 0 0 | 0 1 2 10 | 50 1000
    assert iqm(values) == pytest.approx((0 + 1 + 2 + 10) / 4)
    # n = 12: a quarter is 3 values each side
    twelve = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 100.0, 200.0, 400.0]
    assert iqm(twelve) == pytest.approx(sum([4.0, 5.0, 6.0, 7.0, 8.0, 9.0]) / 6)


def test_the_bootstrap_resamples_within_each_stratum_never_across():
    # Each stratum is constant: a stratified resample always holds four 0s and four 10s, so every
    # bootstrap mean is 5 and the interval is exactly (5, 5); resampling the pooled runs would spread it.
    low, high = stratified_bootstrap_ci([[0.0] * 4, [10.0] * 4], np.mean, n_resamples=300)
    assert low == pytest.approx(5.0) and high == pytest.approx(5.0)
    # unequal strata: the statistic is over all values, each stratum keeping its size
    low, high = stratified_bootstrap_ci([[0.0] * 2, [10.0] * 6], np.mean, n_resamples=300)
    assert low == pytest.approx(7.5) and high == pytest.approx(7.5)


def test_edge_sizes_of_the_summaries():
    assert iqm([5.0]) == 5.0 and iqm([1.0, 3.0]) == 2.0  # too few to trim: the mean
    assert math.isnan(median_of([])) and median_of([3.0, 1.0, 2.0]) == 2.0
    assert math.isnan(median_over([])) and median_over([4.0, 1.0]) == 2.5


def test_bootstrap_intervals_are_reproducible_from_their_seed():
    strata = [[0.0, 1.0, 5.0, 2.0], [3.0, 8.0, 1.0]]
    assert stratified_bootstrap_ci(strata, np.mean, seed=3) == stratified_bootstrap_ci(strata, np.mean, seed=3)
    assert stratified_bootstrap_ci(strata, np.mean, seed=3) != stratified_bootstrap_ci(strata, np.mean, seed=4)
    x, y = {"31": [1.0, 4.0, 2.0], "35": [3.0, 0.0]}, {"31": [0.0, 2.0, 5.0], "35": [1.0, 2.0]}
    assert probability_of_improvement(x, y, seed=1) == probability_of_improvement(x, y, seed=1)


def test_probability_of_improvement_pairs_each_stratum_with_itself():
    # route 31: x beats y (1); route 35: x loses (0): P = 0.5. Comparing x's route 35 with anything but
    # y's route 35 (x's own runs, a tie) would give 0.75.
    x, y = {"31": [1.0], "35": [5.0]}, {"31": [0.0], "35": [10.0]}
    assert probability_of_improvement(x, y)[0] == pytest.approx(0.5)


def test_iqm_of_fixed_arrays():
    assert iqm(np.arange(1, 9)) == 4.5  # drops 1, 2 and 7, 8: mean of 3..6
    assert iqm([-100.0, 1, 2, 3, 4, 5, 6, 1000.0]) == 3.5  # the outliers and the next ones go
    assert iqm([2.0, 2.0, 2.0]) == 2.0
    assert math.isnan(iqm([]))
    assert np.allclose(iqm(np.array([[1, 2, 3, 4], [10, 20, 30, 40]]), axis=-1), [2.5, 25.0])


@pytest.mark.parametrize("statistic", [np.mean, iqm], ids=["mean", "iqm"])
def test_stratified_bootstrap_ci_covers_the_true_value(statistic):
    # Three routes with runs ~ N(-1, 1), N(0, 1), N(1, 1), ten each: the pooled distribution is
    # symmetric about 0, so both its mean and its IQM are 0.
    # Percentile intervals of 30 runs cover a little under nominal (~93% here): 300 datasets put the
    # bounds 85% and 99% several standard errors (1.5 points) away from it, so the test is not at an edge.
    rng = np.random.default_rng(12345)
    covered, widths = 0, []
    for dataset in range(300):
        strata = [rng.normal(centre, 1.0, size=10) for centre in (-1.0, 0.0, 1.0)]
        low, high = stratified_bootstrap_ci(strata, statistic, n_resamples=500, seed=dataset)
        covered += low <= 0.0 <= high
        widths.append(high - low)
    assert covered >= 255, f"{covered}/300 intervals covered the true value"
    assert covered <= 297  # an interval that always covers is too wide to be a 95% interval
    # The standard error of a 30-run mean of this design is sqrt(1/30) = 0.18: a 95% interval ~0.7 wide.
    assert 0.4 < float(np.median(widths)) < 1.1


def test_bootstrap_holds_single_run_strata_fixed_and_needs_two_runs_somewhere():
    assert all(math.isnan(v) for v in stratified_bootstrap_ci([[1.0], [2.0], [3.0]]))
    # Only the second stratum varies: the mean is (10 + sum of 2 resampled values) / 3.
    low, high = stratified_bootstrap_ci([[10.0], [0.0, 3.0]], np.mean, n_resamples=400)
    assert low == pytest.approx(10 / 3) and high == pytest.approx(16 / 3)


def test_probability_of_improvement_known_cases():
    same = {"31": [1.0, 2.0, 3.0], "35": [4.0, 5.0]}
    assert probability_of_improvement(same, same)[0] == 0.5
    better = {"31": [10.0, 11.0, 12.0]}
    worse = {"31": [1.0, 2.0]}
    assert probability_of_improvement(better, worse) == (1.0, 1.0, 1.0)
    assert probability_of_improvement(worse, better) == (0.0, 0.0, 0.0)
    # Ties count one half: 3 > 1, 3 = 3, 4 > 1, 4 > 3 -> 3.5 of 4 pairs.
    assert probability_of_improvement({"a": [3.0, 4.0]}, {"a": [1.0, 3.0]})[0] == 0.875
    # Averaged over the routes both have: better on one, worse on the other; route "x" only in one.
    mixed = probability_of_improvement(
        {"a": [5.0, 6.0], "b": [0.0, 1.0], "x": [9.0]}, {"a": [1.0, 2.0], "b": [5.0, 6.0]}
    )
    assert mixed[0] == 0.5
    assert all(math.isnan(v) for v in probability_of_improvement({"a": [1.0]}, {"b": [1.0]}))


def test_probability_of_improvement_is_mann_whitney_u_over_nm():
    rng = np.random.default_rng(3)
    x, y = rng.integers(0, 5, size=7).astype(float), rng.integers(0, 5, size=4).astype(float)  # many ties
    u = scipy.stats.mannwhitneyu(x, y).statistic
    assert _greater_fraction(x, y) == pytest.approx(u / (len(x) * len(y)))
    p, low, high = probability_of_improvement({"r": x}, {"r": y}, n_resamples=300)
    assert p == pytest.approx(u / 28) and low <= p <= high


def test_episodes_to_threshold_on_a_hand_made_curve():
    rewards = [-10.0, -10.0, 0.0, 0.0, 0.0]
    # Window 2, full windows only: -10, -5, 0 -> reached after the 4th episode.
    assert episodes_to_threshold(rewards, 0.0, window=2) == 4
    assert episodes_to_threshold(rewards, -5.0, window=2) == 3
    assert episodes_to_threshold(rewards, -10.0, window=2) == 2
    # A lucky first episode is not a learned policy: the first full window is -5.
    assert episodes_to_threshold([0.0, -10.0, -10.0], 0.0, window=2) is None
    assert episodes_to_threshold([-1.0] * 10, 0.0, window=3) is None


def test_best_smoothed_counts_full_windows_only():
    # Trailing window 3 over [-32, -35, -35, -34, -33]: -32, -33.5, -34, -34.67, -34 -> the full
    # windows start at the third point, so a lucky first episode (-32) is not the best.
    smoothed = moving_average([-32.0, -35.0, -35.0, -34.0, -33.0], 3)
    assert best_smoothed(smoothed, 3) == pytest.approx(-34.0)
    assert best_smoothed(smoothed, 1) == pytest.approx(-32.0)
    assert math.isnan(best_smoothed(smoothed[:2], 3))


def test_median_of_moving_averages_over_seeds():
    curves = [[1.0, 3.0, 5.0, 7.0], [3.0, 5.0, 7.0, 9.0], [2.0, 2.0, 2.0, 2.0, 100.0]]
    curve = median_curve(curves, window=2)  # cut to the shortest run: 4 episodes
    # Moving averages: [1, 2, 4, 6], [3, 4, 6, 8], [2, 2, 2, 2].
    assert curve["episode"].tolist() == [1, 2, 3, 4]
    assert curve["median"].tolist() == [2.0, 2.0, 4.0, 6.0]
    assert curve["low"].tolist() == [1.0, 2.0, 2.0, 2.0]
    assert curve["high"].tolist() == [3.0, 4.0, 6.0, 8.0]
    assert len(median_curve([], window=2)["median"]) == 0


def test_reward_against_env_steps_places_each_episode_at_its_end_and_cuts_to_the_shortest_run():
    # run a: four episodes of 100 steps (ends 100..400); run b: two of 200 steps (ends 200, 400)
    a = [(100, -30.0), (100, -20.0), (100, -10.0), (100, 0.0)]
    b = [(200, -30.0), (200, -10.0)]
    curve = median_curve_over_steps([a, b], window=1, points=3)
    assert curve["env_steps"].tolist() == [200.0, 300.0, 400.0]  # from the latest first end to the earliest last
    # at 200 steps: a -20, b -30; at 300: a -10, b halfway (-20); at 400: a 0, b -10
    assert curve["median"].tolist() == pytest.approx([-25.0, -15.0, -5.0])
    assert curve["low"].tolist() == pytest.approx([-30.0, -20.0, -10.0])
    assert curve["high"].tolist() == pytest.approx([-20.0, -10.0, 0.0])
    assert len(median_curve_over_steps([], window=3)["median"]) == 0


def test_median_of_counts_never_as_infinitely_late():
    assert median_of([10, None, 30]) == 30.0
    assert median_of([None, None, 5]) == math.inf
    assert math.isnan(median_of([]))
