"""How a result's probe reads as numbers: the summary rule every table, the scatter and the probe curve
share (a rule of the record, so it sits here, below the stages that write and read it)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

#: The ridge-grid end at which a probe predicts its training mean (``ridge_at_edge`` value).
MEAN_PREDICTOR_EDGE = "largest"


def mean_predicted(probe: Mapping[str, Any], tap: str) -> set[str]:
    """The targets of ``tap`` whose chosen ridge is the grid's largest: the probe predicts their training
    mean, so their R^2 is the mean predictor's, not the features' (probes without ``ridge_at_edge``: none)."""
    edges = (probe.get("ridge_at_edge") or {}).get(tap) or {}
    return {t for t, edge in edges.items() if edge == MEAN_PREDICTOR_EDGE}


def probe_values(probe: dict[str, Any] | None) -> dict[str, float]:
    """``tap`` (mean R^2 over the counted targets: the probe's ``targets``, all for probes without it) and
    ``tap.target`` values (every target) of one run's probe.

    A target the probe could only predict by its training mean (:func:`mean_predicted`) scores 0 in the
    tap's mean (the mean predictor's R^2 by definition, not its noisy held-out value) and has no
    ``tap.target`` value: its key goes to ``tap.target.mean`` (1.0) instead, so no table prints the mean
    predictor's number as an encoder's. ``tap.mean`` counts the tap's counted targets that were so, and
    ``tap.counted`` how many targets the tap's mean counts.
    """
    if not probe:
        return {}
    values = {}
    counted = probe.get("targets")
    for tap, targets in (probe.get("r2") or {}).items():
        numbers = {t: float(v) for t, v in targets.items() if t != "ridge"}
        mean = mean_predicted(probe, tap)
        counted_here = [t for t in numbers if counted is None or t in counted]
        if counted_here:
            values[tap] = float(np.mean([0.0 if t in mean else numbers[t] for t in counted_here]))
            values[f"{tap}.mean"] = float(sum(1 for t in counted_here if t in mean))
            values[f"{tap}.counted"] = float(len(counted_here))
            values.update({f"{tap}.{t}": v for t, v in numbers.items() if t not in mean})
            values.update({f"{tap}.{t}.mean": 1.0 for t in numbers if t in mean})
    return values
