"""Statistics over episode curves and seeds: the rules tables are built with.

Two views, both written into every table's metadata:

* **The paper's view.** The paper reports the median over seeds of a 100-episode moving average; the
  leaderboard cell for a run is the mean of its last ``LAST_WINDOW`` training episodes, and a table row is
  the median of those over seeds. A run shorter than three windows (a CPU smoke run) uses a third of its
  episodes instead, so its "first" and "last" windows never overlap and learning shows as a difference
  between them. :func:`episodes_to_threshold` counts the episodes until the smoothed reward first
  reaches a threshold.
* **The robust view** (Agarwal et al., *Deep RL at the edge of the statistical precipice*, computed with
  scipy because rliable breaks on pandas 3): the interquartile mean (:func:`iqm`) over all runs x routes,
  a percentile confidence interval from a *stratified* bootstrap (:func:`stratified_bootstrap_ci`: runs
  are resampled within each stratum, a route, as rliable resamples runs within each task), and the
  probability of improvement P(X > Y) of one entry over another (:func:`probability_of_improvement`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from statistics import median
from typing import Any

import numpy as np
import scipy.stats

from offenc_bench.results.summary import (  # noqa: E402, F401 - the record's summary rule, used and re-exported here
    LAST_WINDOW,
    METRICS,
    first_window_means,
    last_window_means,
    run_window,
)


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


def iqm(values: Sequence[float] | np.ndarray, axis: int | None = None) -> float | np.ndarray:
    """Interquartile mean: the mean of the middle 50% (``scipy.stats.trim_mean(x, 0.25)``); NaN if empty.

    It discards the worst and best quarter, so one diverged seed moves it less than the mean, while it
    uses twice the data a median does.
    """
    array = np.asarray(values, dtype=float)
    if array.size == 0:
        return float("nan")
    result = scipy.stats.trim_mean(array, 0.25, axis=axis)
    return float(result) if np.ndim(result) == 0 else result


#: Bootstrap settings every table states: resamples, confidence level and the interval method.
BOOTSTRAP_RESAMPLES = 2000
CONFIDENCE = 0.95


def _stratified_bootstrap(
    strata: Sequence[np.ndarray],
    statistic: Callable[[list[np.ndarray]], np.ndarray],
    *,
    confidence: float,
    n_resamples: int,
    seed: int,
) -> tuple[float, float]:
    """Percentile interval of ``statistic(strata)`` when each stratum is resampled on its own.

    ``statistic`` takes the list of strata, each shaped ``(..., n_i)`` (a leading batch axis during the
    bootstrap), and returns one value per batch element. A stratum of one value has nothing to resample
    and stays fixed; when no stratum has two values the interval is ``(nan, nan)``: one run per stratum
    says nothing about the spread between runs.
    """
    movable = [i for i, s in enumerate(strata) if len(s) >= 2]
    if not movable:
        return float("nan"), float("nan")

    def vectorised(*samples: np.ndarray, axis: int = -1) -> np.ndarray:
        batch = samples[0].shape[:-1]
        parts: list[np.ndarray] = [np.broadcast_to(s, (*batch, len(s))) for s in strata]
        for index, sample in zip(movable, samples, strict=True):
            parts[index] = sample
        return statistic(parts)

    result = scipy.stats.bootstrap(
        tuple(strata[i] for i in movable), vectorised, n_resamples=n_resamples, vectorized=True,
        confidence_level=confidence, method="percentile", rng=np.random.default_rng(seed),
    )
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def stratified_bootstrap_ci(
    strata: Sequence[Sequence[float]],
    statistic: Callable[..., Any] = iqm,
    *,
    confidence: float = CONFIDENCE,
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = 0,
) -> tuple[float, float]:
    """Confidence interval of ``statistic`` over all values of all strata, resampling within each stratum.

    ``statistic(values, axis=-1)`` must reduce the last axis (``iqm`` and ``np.mean`` do). Strata are,
    for a leaderboard entry, its routes; the values in a stratum are its runs' scores on that route.
    """
    arrays = [np.asarray(s, dtype=float) for s in strata if len(s)]
    if not arrays:
        return float("nan"), float("nan")
    return _stratified_bootstrap(
        arrays, lambda parts: statistic(np.concatenate(parts, axis=-1), axis=-1),
        confidence=confidence, n_resamples=n_resamples, seed=seed,
    )


def _greater_fraction(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) over all pairs along the last axis, ties counted 1/2 (the Mann-Whitney U / (n m))."""
    diff = x[..., :, None] - y[..., None, :]
    return (diff > 0).mean(axis=(-2, -1)) + 0.5 * (diff == 0).mean(axis=(-2, -1))


def probability_of_improvement(
    x_strata: Mapping[str, Sequence[float]],
    y_strata: Mapping[str, Sequence[float]],
    *,
    confidence: float = CONFIDENCE,
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = 0,
) -> tuple[float, float, float]:
    """P(X > Y): the chance that a run of X scores above a run of Y on the same stratum, averaged over
    the strata both have, with a stratified-bootstrap percentile interval: ``(p, low, high)``.

    Per stratum it is the Mann-Whitney U statistic over ``n * m`` (ties count one half), as in rliable.
    NaNs when the two share no stratum.
    """
    shared = sorted(k for k in x_strata if k in y_strata and len(x_strata[k]) and len(y_strata[k]))
    if not shared:
        return float("nan"), float("nan"), float("nan")
    xs = [np.asarray(x_strata[k], dtype=float) for k in shared]
    ys = [np.asarray(y_strata[k], dtype=float) for k in shared]
    point = float(np.mean([
        scipy.stats.mannwhitneyu(x, y, alternative="two-sided").statistic / (len(x) * len(y))
        for x, y in zip(xs, ys, strict=True)
    ]))
    count = len(shared)
    low, high = _stratified_bootstrap(
        [*xs, *ys],
        lambda parts: np.mean([_greater_fraction(parts[i], parts[count + i]) for i in range(count)], axis=0),
        confidence=confidence, n_resamples=n_resamples, seed=seed,
    )
    return point, low, high


def episodes_to_threshold(rewards: Sequence[float], threshold: float, window: int) -> int | None:
    """Episodes until the ``window``-episode moving average of ``rewards`` first reaches ``threshold``.

    Only full windows count (a lucky first episode is not a learned policy); ``None`` if never reached.
    """
    smoothed = moving_average(list(rewards), window)
    for index in range(window - 1, len(smoothed)):
        if smoothed[index] >= threshold:
            return index + 1
    return None


def best_smoothed(smoothed: Sequence[float], window: int) -> float:
    """Best point of a ``window``-episode moving average, over full windows only; NaN if none is full.

    The first points of a trailing average hold one, two, ... episodes, so their maximum is whichever
    early episode was luckiest, not what the agent learned (the same rule as ``episodes_to_threshold``).
    """
    full = np.asarray(smoothed, dtype=float)[max(window, 1) - 1 :]
    return float(full.max()) if full.size else float("nan")


def median_curve(curves: Sequence[Sequence[float]], window: int) -> dict[str, np.ndarray]:
    """The paper's curve: per episode index, the median over seeds of each run's moving average.

    Runs are cut to the shortest one so every point is a median over all seeds. Returns ``episode``
    (1-based), ``median`` and the seed band ``low``/``high`` (min and max over seeds).
    """
    length = min((len(c) for c in curves), default=0)
    if length == 0:
        empty = np.zeros(0)
        return {"episode": empty, "median": empty, "low": empty, "high": empty}
    smoothed = np.array([moving_average(list(c)[:length], window) for c in curves])
    return {
        "episode": np.arange(1, length + 1),
        "median": np.median(smoothed, axis=0),
        "low": smoothed.min(axis=0),
        "high": smoothed.max(axis=0),
    }


def median_curve_over_steps(
    runs: Sequence[Sequence[tuple[float, float]]], window: int, points: int = 200
) -> dict[str, np.ndarray]:
    """Reward against env steps: per run, each episode's moving-average reward placed at the run's env steps
    when it ended (``runs``: per run, ``(steps, reward)`` per episode in finishing order; an episode's end is
    approximated by the running sum of episode lengths), interpolated onto a common grid up to the shortest
    run's last point; the median over runs and the min-max band. Returns ``env_steps``, ``median``,
    ``low``, ``high``."""
    series = []
    for episodes in runs:
        if not episodes:
            continue
        ends = np.cumsum([float(s) for s, _ in episodes])
        series.append((ends, np.array(moving_average([float(r) for _, r in episodes], window))))
    if not series:
        empty = np.zeros(0)
        return {"env_steps": empty, "median": empty, "low": empty, "high": empty}
    start, stop = max(s[0][0] for s in series), min(s[0][-1] for s in series)
    grid = np.linspace(start, stop, points) if stop > start else np.array([stop])
    values = np.array([np.interp(grid, ends, smoothed) for ends, smoothed in series])
    return {"env_steps": grid, "median": np.median(values, axis=0), "low": values.min(axis=0),
            "high": values.max(axis=0)}


def median_of(values: Sequence[float | None]) -> float:
    """Median where ``None`` means "never" (infinitely late); NaN if empty, ``inf`` if the median never."""
    if not values:
        return float("nan")
    return float(median([math.inf if v is None else float(v) for v in values]))
