"""Linear probes: how much driving-relevant state a frozen encoder's features hold.

The paper sets RL score against representation quality; we measure the latter as the held-out R^2 of a
ridge regression from frozen features to simulator ground truth. Features are the ones the heads see:
``proj`` and ``fmap`` averaged over time (flattened, so spatial layout is available to the probe as it is
to ``avg2d``); an encoder without ``proj`` is probed on ``fmap`` alone.

Targets (:data:`PROBE_TARGETS`; a make-videos corpus stores them as ``probe_<target>`` labels, in the
units its frames show them in, recorded in ``corpus.json``'s ``probe_units`` and in the result's
``units``; the exact definitions are in :mod:`offenc_bench.data.corpus`): ``lateral_offset`` (the ego's
offset from its lane's centre), ``heading_error`` (the car's heading against the road's), ``gap_ahead``
(to the vehicle in its path, capped) and ``road_offset`` (the ego's offset from the road's centre: which
lane, and where in it). All positive to the left. For the top-down ``highway`` corpus all four are pixels
of its frames (offsets = metres / the view's metres per px; heading = how far the road's direction leans
off the car's axis by the frame's top edge; the gap capped at 0.65 of the frame, inside the view); for
the first-person ``bullet`` corpus the offsets and heading are image columns (where the lane's / road's
centre line crosses the bottom row, the road's vanishing point) and the gap is in metres. R^2 does not
depend on a target's unit; the units say what the frame can show: a target that varies by less than a
pixel is one no encoder can be asked to see (at 48 px a lane is 3-4 px wide, so ``lateral_offset`` has
an sd under one pixel there, and ``road_offset`` carries the lateral position at that size).

Rules (written into the result):

* features and targets are standardised on the training split;
* each target gets its own ridge strength, picked from :data:`RIDGES` by 5-fold cross-validation on the
  training split with folds of whole videos (clips of one video are near-duplicates, and every video of
  a make-videos corpus has its own look, so random folds would reward memorising a video): the best
  strength, unless it beats the grid's largest (a mean predictor) by less than two standard errors over
  the folds (:func:`choose_ridges`);
* R^2 is reported on the held-out split (the corpus' ``val`` videos, none seen in training), per feature
  tap and target, with a 95% percentile interval from :data:`RESAMPLES` bootstrap resamples of the
  held-out *videos* (not clips: one video's clips are near-duplicates), seeded;
* a ridge strength at either end of the grid is flagged (``ridge_at_edge``) and warned about
  (:class:`ProbeWarning`): at the largest the probe predicts about the training mean for that target (its
  R^2 ~ 0 says nothing about the features), at the smallest the grid may stop short of the best one.

A probe table means something only between two reference rows computed on the same clips
(:mod:`offenc_bench.run.probe.references`): raw pixels (below) and a 3D-ResNet18 of the encoder's width
(plain: no preset) trained on the targets themselves (above).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from offenc_bench.data.recording import PROBE_TARGETS  # the corpus's probe targets, in result order

#: Ridge strengths tried by cross-validation (on standardised features, per sample). The largest, 1e4,
#: is a mean predictor at our feature counts (board-sanity flags a probe that picks it).
RIDGES: tuple[float, ...] = tuple(10.0**k for k in range(-5, 5))
#: How many standard errors (over the folds) the best ridge strength's cross-validated R^2 must beat the
#: largest strength's (a mean predictor) by to be chosen (:func:`choose_ridges`).
SIGNIFICANCE = 2.0
#: Bootstrap resamples of the held-out videos, the interval's confidence and the resampling seed.
RESAMPLES = 1000
CONFIDENCE = 0.95
BOOTSTRAP_SEED = 0
#: The taps probed, in result order (those an encoder returns).
PROBE_TAPS = ("proj", "fmap")
RULE = ("ridge regression on standardised features, one ridge strength per target by 5-fold CV on the "
        f"training split (folds of whole videos; the largest unless the best beats it by {SIGNIFICANCE:g} "
        f"standard errors), R^2 on the held-out val videos with a {CONFIDENCE:.0%} percentile interval "
        f"from {RESAMPLES} bootstrap resamples of those videos (seed {BOOTSTRAP_SEED}); targets in the "
        "corpus' probe_units")


class ProbeWarning(UserWarning):
    """A probe result that must not be read at face value (a ridge strength at the edge of the grid)."""


def probe_features(taps: Mapping[str, torch.Tensor]) -> dict[str, np.ndarray]:
    """The probe inputs of the taps present: ``proj`` as is, ``fmap`` averaged over time, both flattened
    (brought to the CPU: the encoder may run on a GPU)."""
    features = {}
    for name in PROBE_TAPS:
        if name in taps:
            value = taps[name].mean(dim=2) if name == "fmap" else taps[name]
            features[name] = value.reshape(value.shape[0], -1).double().cpu().numpy()
    if not features:
        raise ValueError(f"the encoder returned taps {sorted(taps)}; the probe needs fmap (and reads proj "
                         "if present)")
    return features


def model_device(module: torch.nn.Module) -> torch.device:
    """Where a module's parameters (or buffers) live; the CPU for a module with neither."""
    for tensor in (*module.parameters(), *module.buffers()):
        return tensor.device
    return torch.device("cpu")


def encode(encoder: torch.nn.Module, clips: Iterable[torch.Tensor]) -> dict[str, np.ndarray]:
    """Run a frozen encoder over batches of clips (each moved to the encoder's device); concatenated probe
    features per tap, on the CPU."""
    parts: dict[str, list[np.ndarray]] = {}
    encoder.eval()
    device = model_device(encoder)
    with torch.inference_mode():
        for batch in clips:
            for name, value in probe_features(encoder(batch.to(device))).items():
                parts.setdefault(name, []).append(value)
    return {name: np.concatenate(values) for name, values in parts.items()}


def _standardise(train: np.ndarray, test: np.ndarray, clip: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Both sets in the training set's units; with ``clip`` the held-out values are first clipped to the
    training range and a spread under 1/1000 of the median unit's is raised to that (features only, never
    targets). Why: a unit almost constant on the training clips
    that swings on an unseen video gets a standardised value of thousands there, and whatever weight
    the ridge gave it makes the held-out R^2 meaningless (the encoder board's DPC at step 1500: R^2
    -119 / -59 / -730 on lateral offset / heading / road offset; 0.11 / 0.30 / 0.70 with both guards)."""
    if clip:
        test = np.clip(test, train.min(axis=0), train.max(axis=0))
    mean, std = train.mean(axis=0), train.std(axis=0)
    if clip:  # a unit whose spread is under 1/1000 of the typical unit's stays that small (all but dead)
        live = std[std >= 1e-8]
        std = np.maximum(std, 1e-3 * float(np.median(live))) if live.size else std
    std[std < 1e-8] = 1.0  # constant features carry nothing; keep them at zero instead of dividing by 0
    return (train - mean) / std, (test - mean) / std


def ridge_path(x: np.ndarray, y: np.ndarray, test_x: np.ndarray, ridges: Sequence[float]) -> np.ndarray:
    """Predictions ``(len(ridges), len(test_x), targets)`` of ridge fits for every strength at once (one
    SVD of ``x``: ``w = V diag(s / (s^2 + ridge n)) U^T y``, the closed form ``(x^T x + ridge n I)^-1 x^T y``)."""
    u, s, vt = np.linalg.svd(x, full_matrices=False)
    projected_y = u.T @ y  # (r, targets)
    projected_x = test_x @ vt.T  # (m, r)
    shrink = s[None, :] / (s[None, :] ** 2 + np.asarray(ridges, float)[:, None] * len(x))  # (ridges, r)
    return np.einsum("mr,kr,rt->kmt", projected_x, shrink, projected_y)


def r2(y: np.ndarray, prediction: np.ndarray) -> np.ndarray:
    """Coefficient of determination per column (1 = perfect, 0 = the mean, negative = worse)."""
    residual = ((y - prediction) ** 2).sum(axis=0)
    total = ((y - y.mean(axis=0)) ** 2).sum(axis=0)
    return 1.0 - residual / np.maximum(total, 1e-12)


def cv_folds(samples: int, groups: np.ndarray | None = None, folds: int = 5) -> list[np.ndarray]:
    """Boolean held-out masks of the cross-validation folds.

    With ``groups`` (a video index per sample) the folds are made of whole groups, dealt round-robin in
    order of first appearance; with fewer than two groups, or without them, contiguous blocks of samples.
    """
    if groups is not None and len(np.unique(groups)) >= 2:
        unique = list(dict.fromkeys(np.asarray(groups).tolist()))
        count = min(folds, len(unique))
        fold_of = {g: k % count for k, g in enumerate(unique)}
        assignment = np.array([fold_of[g] for g in np.asarray(groups).tolist()])
        return [assignment == k for k in range(count)]
    bounds = np.linspace(0, samples, folds + 1).astype(int)
    masks = []
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        held = np.zeros(samples, bool)
        held[lo:hi] = True
        masks.append(held)
    return masks


def choose_ridges(
    x: np.ndarray, y: np.ndarray, ridges: Sequence[float] = RIDGES, folds: int = 5,
    groups: np.ndarray | None = None,
) -> np.ndarray:
    """Per target column, the ridge strength with the best mean cross-validated R^2 over :func:`cv_folds`,
    unless it beats the grid's largest (about the training mean) by less than :data:`SIGNIFICANCE`
    standard errors of the per-fold difference: then the largest. A target the features do not predict
    so gets the largest strength (a mean predictor, flagged) rather than whichever near-zero score
    happened to be highest (a mean predictor scores a little below 0 on a held-out fold)."""
    masks = cv_folds(len(x), groups, folds)
    scores = np.stack([
        np.stack([r2(y[held], p) for p in ridge_path(x[~held], y[~held], x[held], ridges)]) for held in masks
    ])  # (folds, ridges, targets)
    order = np.argsort(ridges)
    grid, largest = np.asarray(ridges, float), int(order[-1])
    chosen = []
    for t in range(y.shape[1]):
        best = int(np.argmax(scores[:, :, t].mean(axis=0)))
        gain = scores[:, best, t] - scores[:, largest, t]
        error = gain.std(ddof=1) / np.sqrt(len(gain)) if len(gain) > 1 else 0.0
        chosen.append(grid[best] if gain.mean() > SIGNIFICANCE * error else grid[largest])
    return np.array(chosen)


@dataclass(frozen=True)
class ProbeFit:
    """A fitted probe on held-out data: R^2 and chosen ridge strength per target, the standardised
    held-out targets and their predictions (for the bootstrap)."""

    r2: np.ndarray
    ridges: np.ndarray
    test_y: np.ndarray
    prediction: np.ndarray


def linear_probe(
    train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray,
    groups: np.ndarray | None = None, ridges: Sequence[float] = RIDGES,
) -> ProbeFit:
    """Held-out R^2 per target column with one ridge strength per target (``groups``: see :func:`cv_folds`)."""
    train_x, test_x = _standardise(np.asarray(train_x, float), np.asarray(test_x, float), clip=True)
    train_y, test_y = _standardise(np.asarray(train_y, float), np.asarray(test_y, float))
    chosen = choose_ridges(train_x, train_y, ridges, groups=groups)
    prediction = np.empty_like(test_y)
    for ridge in np.unique(chosen):
        columns = chosen == ridge
        prediction[:, columns] = ridge_path(train_x, train_y[:, columns], test_x, [ridge])[0]
    return ProbeFit(r2(test_y, prediction), chosen, test_y, prediction)


def bootstrap_r2(
    y: np.ndarray, prediction: np.ndarray, groups: np.ndarray, resamples: int = RESAMPLES,
    confidence: float = CONFIDENCE, seed: int = BOOTSTRAP_SEED,
) -> tuple[np.ndarray, np.ndarray]:
    """Percentile interval ``(low, high)`` per target of the R^2 over resamples of whole groups (videos):
    each resample draws as many groups as there are, with replacement, and scores all their samples
    (resamples in which a target is constant are left out; NaN bounds when all are)."""
    ids, index = np.unique(np.asarray(groups), return_inverse=True)
    if len(ids) < 2:
        raise ValueError(f"a bootstrap over videos needs at least two held-out videos, got {len(ids)}")
    # Per-group sufficient statistics, so a resample is a weighted sum (weights: how often it was drawn).
    count = np.bincount(index, minlength=len(ids)).astype(float)
    sums = np.stack([np.bincount(index, y[:, t], len(ids)) for t in range(y.shape[1])], axis=1)
    squares = np.stack([np.bincount(index, y[:, t] ** 2, len(ids)) for t in range(y.shape[1])], axis=1)
    errors = np.stack([np.bincount(index, (y[:, t] - prediction[:, t]) ** 2, len(ids))
                       for t in range(y.shape[1])], axis=1)
    rng = np.random.default_rng(seed)
    weights = rng.multinomial(len(ids), np.full(len(ids), 1 / len(ids)), size=resamples).astype(float)
    n = weights @ count
    total = weights @ squares - (weights @ sums) ** 2 / n[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        # a resample whose target does not vary (one video drawn, its gap at the cap) has no R^2: left out
        values = np.where(total > 1e-9 * n[:, None], 1.0 - (weights @ errors) / total, np.nan)
    tail = (1 - confidence) / 2 * 100
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: no interval (NaN)
        return np.nanpercentile(values, tail, axis=0), np.nanpercentile(values, 100 - tail, axis=0)


def edge_of_grid(ridge: float, ridges: Sequence[float] = RIDGES) -> str | None:
    """``"smallest"`` or ``"largest"`` when ``ridge`` is that end of the grid, else None."""
    if ridge <= min(ridges):
        return "smallest"
    if ridge >= max(ridges):
        return "largest"
    return None


EDGE_MEANING = {
    "largest": "the probe predicts about the training mean there (that R^2 says nothing about the features; "
               "the tables print 'mean' for it)",
    "smallest": "the grid may stop short of the best strength (the R^2 may be a little low)",
}


def score_taps(
    label: str, train_x: Mapping[str, np.ndarray], train_y: np.ndarray, test_x: Mapping[str, np.ndarray],
    test_y: np.ndarray, train_videos: np.ndarray, test_videos: np.ndarray,
    counted: Sequence[str] | None = None,
) -> dict[str, Any]:
    """The probe of each feature tap: ``r2`` (per tap, ``ridge`` = the largest per-target strength of the
    counted targets and R^2 per target), ``ci`` (``[low, high]`` per tap and target, null with fewer than
    two held-out videos), ``ridges`` (per tap and target) and ``ridge_at_edge`` (per tap, the targets whose
    strength is an end of the grid and which end); warns with one :class:`ProbeWarning` per end of the grid
    that counted targets hit, naming each tap and target. ``label`` names what was probed, for the warnings. ``counted`` (default all of
    :data:`PROBE_TARGETS`) are the targets the summary counts; every target is still fitted and reported."""
    counted = list(counted or PROBE_TARGETS)
    out: dict[str, dict[str, Any]] = {"r2": {}, "ci": {}, "ridges": {}, "ridge_at_edge": {}}
    intervals = len(np.unique(test_videos)) >= 2
    if not intervals:
        warnings.warn(f"probe of {label}: fewer than two held-out videos, so no confidence interval (ci null)",
                      ProbeWarning, stacklevel=2)
    for tap in train_x:
        fit = linear_probe(train_x[tap], train_y, test_x[tap], test_y, groups=train_videos)
        ridge = max(float(v) for t, v in zip(PROBE_TARGETS, fit.ridges, strict=True) if t in counted)
        out["r2"][tap] = {"ridge": ridge,
                          **{t: round(float(v), 4) for t, v in zip(PROBE_TARGETS, fit.r2, strict=True)}}
        if intervals:
            low, high = bootstrap_r2(fit.test_y, fit.prediction, test_videos)
            out["ci"][tap] = {
                t: [round(float(lo), 4), round(float(hi), 4)] if np.isfinite([lo, hi]).all() else None
                for t, lo, hi in zip(PROBE_TARGETS, low, high, strict=True)
            }
        else:
            out["ci"][tap] = {t: None for t in PROBE_TARGETS}
        out["ridges"][tap] = {t: float(v) for t, v in zip(PROBE_TARGETS, fit.ridges, strict=True)}
        edges = {t: edge for t, v in zip(PROBE_TARGETS, fit.ridges, strict=True) if (edge := edge_of_grid(v))}
        out["ridge_at_edge"][tap] = edges
    # one line per probed encoder and grid end, naming every tap and counted target there (the suite's
    # uncounted targets warn nothing): a log of a whole suite stays readable
    for edge in ("largest", "smallest"):
        where = [f"{tap}: {', '.join(t for t in edges if t in counted and edges[t] == edge)}"
                 for tap, edges in out["ridge_at_edge"].items()
                 if any(t in counted and e == edge for t, e in edges.items())]
        if where:
            warnings.warn(f"probe of {label}: the ridge strength is the {edge} of the grid for "
                          f"{'; '.join(where)}: {EDGE_MEANING[edge]}", ProbeWarning, stacklevel=2)
    out["targets"] = counted
    return out


# -- the corpus side ---------------------------------------------------------------------------------------


@dataclass
class ProbeData:
    """The probe's clips (batches of float ``(B, 3, T, H, W)``), targets ``(N, len(PROBE_TARGETS))``
    and video ids of both splits, and the targets' units."""

    train_clips: list[torch.Tensor]
    train_y: np.ndarray
    train_videos: np.ndarray
    test_clips: list[torch.Tensor]
    test_y: np.ndarray
    test_videos: np.ndarray
    units: dict[str, str]
    stride: int = 1  # video frames between a clip's frames: the run's frame interval x the corpus' fps


def probe_units(data: str | Path) -> dict[str, str]:
    """The unit of each probe target from ``corpus.json``; ``ValueError`` for a corpus without them."""
    info = json.loads((Path(data) / "corpus.json").read_text())
    units = info.get("probe_units")
    if not isinstance(units, dict) or set(PROBE_TARGETS) - set(units):
        raise ValueError(
            f"{data}: corpus version {info.get('version')} has no probe targets in image units (probe_units); "
            "render it again with this version's `offenc-bench make-videos`"
        )
    return {t: str(units[t]) for t in PROBE_TARGETS}


def _labelled(
    source: Any, split: str, clips: int, image_size: int, seed: int, stride: int
) -> tuple[list, np.ndarray, np.ndarray]:
    """``clips`` labelled clips of ``split`` in batches, their targets and their video ids."""
    from offenc_bench.data import AugmentConfig, make_loader

    loader = make_loader(source, "labelled", image_size=image_size, batch_size=min(32, clips), num_workers=0,
                         seed=seed, augment=AugmentConfig.none(), hflip=False, split=split, targets=True,
                         stride=stride)
    batches, targets, videos, count = [], [], [], 0
    for batch in loader:
        batches.append(batch["clips"])
        targets.append(np.column_stack([batch[f"probe_{k}"].numpy() for k in PROBE_TARGETS]))
        videos.append(batch["video"].numpy())
        count += len(batch["clips"])
        if count >= clips:
            break
    return batches, np.concatenate(targets)[:clips], np.concatenate(videos)[:clips]


def load_probe_data(data: str | Path, clips: int, image_size: int,
                    frame_interval: float | None = None) -> ProbeData:
    """``clips`` training clips and a quarter as many (at least 8) from the val split, seeded (the same
    clips for every encoder and for the reference rows), their frames ``frame_interval`` seconds apart (the
    env's step, so the probe sees the time scale the RL frame stack has; None: 0.1 s, the envs' default;
    see :mod:`offenc_bench.data.frame_rate`)."""
    from offenc_bench.data import open_source
    from offenc_bench.data.frame_rate import DEFAULT_FRAME_INTERVAL, clip_stride

    units = probe_units(data)
    source = open_source(data)
    if not source.has_labels:
        raise ValueError(f"{data}: the probe needs a labelled corpus; render one with `offenc-bench make-videos`")
    stride = clip_stride(source, frame_interval or DEFAULT_FRAME_INTERVAL)
    train = _labelled(source, "train", clips, image_size, seed=0, stride=stride)
    test = _labelled(source, "val", max(8, clips // 4), image_size, seed=1, stride=stride)
    return ProbeData(*train, *test, units=units, stride=stride)


def probe_entry(data: str | Path, probe: ProbeData, scores: Mapping[str, Any]) -> dict[str, Any]:
    """The result's ``probe`` entry around :func:`score_taps`' output: rule, data, units, counts, bootstrap."""
    return {
        "rule": RULE, "data": str(data), "units": dict(probe.units),
        "clips": {"train": len(probe.train_y), "val": len(probe.test_y)}, "stride": probe.stride,
        "videos": {"train": len(np.unique(probe.train_videos)), "val": len(np.unique(probe.test_videos))},
        "bootstrap": {"unit": "val video", "resamples": RESAMPLES, "confidence": CONFIDENCE,
                      "seed": BOOTSTRAP_SEED},
        **scores,
    }


def clip_diagnostics(train_x: Mapping[str, np.ndarray], test_x: Mapping[str, np.ndarray],
                     probe: ProbeData) -> dict[str, Any]:
    """The feature diagnostics (:mod:`offenc_bench.run.probe.diagnostics`) of every tap of an encoder's probe
    features on ``probe``'s train and val clips together."""
    from offenc_bench.run.probe.diagnostics import tap_diagnostics

    n, m = len(probe.train_y), len(probe.test_y)
    return tap_diagnostics({k: np.concatenate([train_x[k][:n], test_x[k][:m]]) for k in train_x},
                           np.concatenate([probe.train_videos, probe.test_videos]))


def run_probe(
    encoder: torch.nn.Module, data: str | Path, clips: int, image_size: int, probe: ProbeData | None = None,
    label: str | None = None, frame_interval: float | None = None, targets: Sequence[str] | None = None,
    taps: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Probe ``encoder`` on a corpus: ``clips`` training clips, a quarter as many from its val split
    (``probe``: those clips, already loaded by :func:`load_probe_data`; ``label``: what the warnings call
    the encoder; ``frame_interval``: seconds between a clip's frames, the env's step; ``targets``: the
    targets its summary counts, see :func:`score_taps`; ``taps``: the feature taps to probe, default every
    tap the encoder returns that the probe reads).

    Returns the result's ``probe`` entry: the rule, the corpus, the targets' units, the clip and video
    counts, the bootstrap settings and per tap and target the held-out R^2 (``r2``, with the largest
    chosen ``ridge`` per tap), its interval (``ci``), the chosen strengths (``ridges``) and those at an end
    of the grid (``ridge_at_edge``); and ``diagnostics``, per tap the encoder returns, the feature
    diagnostics of :mod:`offenc_bench.run.probe.diagnostics` on the same clips (train and val together).
    """
    probe = probe or load_probe_data(data, clips, image_size, frame_interval)
    train_x, test_x = encode(encoder, probe.train_clips), encode(encoder, probe.test_clips)
    # every tap, not only the probed one: a collapsed proj matters even on a board of fmap heads
    diagnostics = clip_diagnostics(train_x, test_x, probe)
    n, m = len(probe.train_y), len(probe.test_y)
    if taps is not None:
        missing = sorted(set(taps) - set(train_x))
        if missing:
            raise ValueError(f"cannot probe taps {missing}: the encoder's probe features are {sorted(train_x)}")
        train_x, test_x = ({k: v for k, v in x.items() if k in taps} for x in (train_x, test_x))
    scores = score_taps(label or f"encoder {type(encoder).__name__}", {k: v[:n] for k, v in train_x.items()},
                        probe.train_y, {k: v[:m] for k, v in test_x.items()}, probe.test_y, probe.train_videos,
                        probe.test_videos, counted=targets)
    return {**probe_entry(data, probe, scores), "diagnostics": diagnostics}
