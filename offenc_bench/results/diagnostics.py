"""The collapse rule of the feature diagnostics a result's probe carries (computed by
:mod:`offenc_bench.run.probe.diagnostics`; read by the report): a rule of the record, so it lives here, below both."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

#: A checkpoint whose top principal component holds more than this share of the variance has collapsed.
TOP_SHARE_LIMIT = 0.5


def collapse_warnings(diagnostics: Mapping[str, Mapping[str, Any]],
                      untrained: Mapping[str, Mapping[str, Any]] | None) -> list[str]:
    """One line per tap that looks collapsed: a participation ratio below the untrained backbone's
    (``untrained``: its diagnostics on the same clips; None skips that test) or a top component over
    :data:`TOP_SHARE_LIMIT` of the variance."""
    lines = []
    for tap, values in diagnostics.items():
        top, ratio = values.get("top_component_share"), values.get("participation_ratio")
        reference = (untrained or {}).get(tap, {}).get("participation_ratio")
        if top is not None and top > TOP_SHARE_LIMIT:
            lines.append(f"{tap}: its top principal component holds {top:.0%} of the variance "
                         f"(over {TOP_SHARE_LIMIT:.0%}: collapsed towards one direction)")
        if ratio is not None and reference is not None and ratio < reference:
            lines.append(f"{tap}: participation ratio {ratio:.1f}, below the untrained backbone's {reference:.1f} "
                         "on the same clips (fewer effective dimensions than no training at all)")
    return lines
