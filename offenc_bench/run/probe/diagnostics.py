"""Feature diagnostics: what a frozen encoder's features look like on the probe's clips, beyond a probe R^2.

A self-supervised objective that makes two clips of one video positives rewards recognising the video; a
collapsed one maps every clip to nearly the same point. Neither shows in a loss curve, and both make a
probe's number hard to read. For each feature tap (the probe's features: ``fmap`` averaged over time and
flattened, ``proj`` as is) on the probe's train and val clips together:

* ``between_video_share`` (and ``within_video_share`` = 1 - it): of the total variance of the
  *standardised* features (each dimension scaled to unit variance, dead ones left out), the share carried
  by the videos' means (the between-group sum of squares over the total). An encoder that mostly tells
  videos apart scores near 1; lateral offset and heading vary inside every video, so an encoder of the
  road keeps a large within-video share.
* ``participation_ratio``: the effective number of dimensions of the *centred, unscaled* features,
  ``(sum l)^2 / sum l^2`` over the covariance's eigenvalues ``l`` (1 = one direction holds everything,
  D = all equal; Gao et al. 2017). Unscaled, because standardising would inflate the dimensions a collapse
  has shrunk to noise.
* ``top_component_share``: the largest eigenvalue's share of the variance (same covariance).
* ``dead_units``: the fraction of dimensions that do not vary over the clips (a ReLU that never fires).

:func:`offenc_bench.results.diagnostics.collapse_warnings` (the rule a reader applies to the record) flags
a checkpoint whose participation ratio is below an untrained backbone's of the same architecture on the
same clips, or whose top component holds more than half the variance.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

#: Bumped when what the diagnostics compute changes (part of the probe cache keys).
VERSION = 1
#: A dimension whose standard deviation over the clips is at most this (relative to the largest
#: dimension's, and absolutely) is dead.
DEAD_TOLERANCE = 1e-6


def feature_diagnostics(features: np.ndarray, videos: np.ndarray) -> dict[str, float | int]:
    """The diagnostics (module docstring) of ``features`` ``(N, D)``, clip ``i`` from video ``videos[i]``."""
    x = np.asarray(features, dtype=np.float64).reshape(len(features), -1)
    videos = np.asarray(videos)
    if len(x) != len(videos) or len(x) < 2:
        raise ValueError(f"feature diagnostics need >= 2 clips with one video id each, got {len(x)} clips and "
                         f"{len(videos)} ids")
    std = x.std(axis=0)
    alive = std > DEAD_TOLERANCE * max(1.0, float(std.max(initial=0.0)))
    result: dict[str, float | int] = {"dead_units": float(1.0 - alive.mean()), "dimensions": int(x.shape[1]),
                                      "clips": int(len(x)), "videos": int(len(np.unique(videos)))}
    if not alive.any():  # every dimension constant: nothing varies, so there is no spectrum to speak of
        return {**result, "between_video_share": float("nan"), "within_video_share": float("nan"),
                "participation_ratio": 0.0, "top_component_share": 1.0}
    live = x[:, alive]
    z = (live - live.mean(axis=0)) / live.std(axis=0)
    total = float((z**2).sum())
    between = 0.0
    for video in np.unique(videos):
        rows = z[videos == video]
        between += len(rows) * float((rows.mean(axis=0) ** 2).sum())
    centred = live - live.mean(axis=0)
    # The covariance's eigenvalues from the singular values of the centred data (the smaller Gram side).
    eigen = np.linalg.svd(centred, compute_uv=False) ** 2 / len(x)
    share = between / total
    return {**result, "between_video_share": share, "within_video_share": 1.0 - share,
            "participation_ratio": float(eigen.sum() ** 2 / (eigen**2).sum()),
            "top_component_share": float(eigen.max() / eigen.sum())}


def tap_diagnostics(taps: Mapping[str, np.ndarray], videos: np.ndarray) -> dict[str, dict[str, float | int]]:
    """:func:`feature_diagnostics` of every tap (``{"fmap": (N, ...), "proj": (N, D)}``)."""
    return {name: feature_diagnostics(value, videos) for name, value in taps.items()}
