"""The feature-diagnostics table: each checkpoint's features on the probe's clips, beside an untrained
backbone's (:mod:`offenc_bench.run.probe.diagnostics`).

A row is one suite x probe clips (in-domain, transfer) x encoder x feature tap: the share of the
standardised variance between videos, the participation ratio (effective dimensions), the top principal
component's share and the dead units, with the untrained backbone's participation ratio on the same clips
and a collapse flag (:func:`~offenc_bench.results.diagnostics.collapse_warnings`), for checkpoints only. Where an encoder's runs
carry different diagnostics (``e2e``, whose encoder each run trains), a cell is their median.
"""

from __future__ import annotations

import html
import json
from collections.abc import Sequence
from typing import Any

import numpy as np

from offenc_bench.report.aggregate import Entry
from offenc_bench.report.markdown_text import md_escape
from offenc_bench.report.probe_table import CLIPS, probe_of
from offenc_bench.results.diagnostics import collapse_warnings

#: The columns: key in a row, title.
COLUMNS = (("between_video_share", "between-video share"), ("participation_ratio", "participation ratio"),
           ("untrained_participation_ratio", "untrained PR"), ("top_component_share", "top component"),
           ("dead_units", "dead units"))


def _median(values: Sequence[float | None]) -> float | None:
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.median(values)) if values else None


def diagnostics_rows(entries: Sequence[Entry]) -> list[dict[str, Any]]:
    """The table's rows (plain values); empty when no probe carries diagnostics."""
    rows: list[dict[str, Any]] = []
    for suite in sorted({e.suite for e in entries}):
        for clips in CLIPS:
            by_encoder: dict[str, list[dict[str, Any]]] = {}
            trained: set[str] = set()  # encoders whose runs loaded a checkpoint: only those can collapse
            for entry in (e for e in entries if e.suite == suite):
                for run in entry.runs:
                    probe = probe_of(run.probe, clips)
                    if probe and probe.get("diagnostics"):
                        by_encoder.setdefault(entry.encoder, []).append(probe)
                        if ((getattr(run, "data", None) or {}).get("provenance") or {}).get("encoder_checkpoint"):
                            trained.add(entry.encoder)
            for encoder, probes in sorted(by_encoder.items()):
                distinct = list({json.dumps([p["diagnostics"], _untrained(p)], sort_keys=True): p
                                 for p in probes}.values())
                for tap in sorted({t for p in distinct for t in p["diagnostics"]}, key=lambda t: (t != "proj", t)):
                    found = [p["diagnostics"][tap] for p in distinct if tap in p["diagnostics"]]
                    untrained = [(_untrained(p) or {}).get(tap, {}).get("participation_ratio") for p in distinct]
                    row = {"suite": suite, "clips": clips, "encoder": encoder, "tap": tap, "probes": len(found)}
                    for key in (k for k, _ in COLUMNS if k != "untrained_participation_ratio"):
                        row[key] = _median([d.get(key) for d in found])
                    row["untrained_participation_ratio"] = _median(untrained)
                    reference = ({tap: {"participation_ratio": row["untrained_participation_ratio"]}}
                                 if row["untrained_participation_ratio"] is not None else None)
                    row["collapse"] = collapse_warnings({tap: row}, reference) if encoder in trained else []
                    rows.append(row)
    return rows


def _untrained(probe: dict[str, Any]) -> dict[str, Any] | None:
    return ((probe.get("references") or {}).get("untrained") or {}).get("diagnostics")


def _flag(row: dict[str, Any]) -> str:
    return "COLLAPSED: " + "; ".join(row["collapse"]) if row["collapse"] else ""


def _cell(row: dict[str, Any], key: str) -> str:
    value = row.get(key)
    if value is None:
        return "n/a"
    return f"{value:.0%}" if key.endswith("share") or key == "dead_units" else f"{value:.1f}"


NOTE = ("Feature diagnostics on the probe's clips (train and val together; the probe's features: fmap averaged "
        "over time, proj as is). between-video share: of the standardised features' variance, the share "
        "carried by the videos' means (an encoder that tells videos apart scores near 100%; lateral offset "
        "and heading vary inside every video). participation ratio: effective dimensions of the unscaled "
        "features, (sum l)^2 / sum l^2 over the covariance's eigenvalues, beside an untrained backbone's of the "
        "same width on the same clips (untrained PR). top component: the largest eigenvalue's share. "
        "COLLAPSED (checkpoints only; an untrained encoder is the floor itself): a participation ratio below "
        "the untrained backbone's, or a top component over 50%.")


def diagnostics_markdown(rows: Sequence[dict[str, Any]]) -> list[str]:
    """``## Feature diagnostics`` and its table, as Markdown lines (none without rows)."""
    if not rows:
        return []
    head = ["suite", "clips", "encoder", "tap", *(title for _, title in COLUMNS), "flag"]
    lines = ["## Feature diagnostics", "", NOTE, "", "| " + " | ".join(head) + " |",
             "|" + "|".join(["---"] * 4 + ["---:"] * len(COLUMNS) + ["---"]) + "|"]
    for r in rows:
        cells = [r["suite"], r["clips"], r["encoder"], r["tap"], *(_cell(r, k) for k, _ in COLUMNS), _flag(r)]
        lines.append("| " + " | ".join(md_escape(c) for c in cells) + " |")
    return lines + [""]


def diagnostics_html(rows: Sequence[dict[str, Any]]) -> str:
    """The diagnostics table as an HTML section (empty without rows)."""
    if not rows:
        return ""
    head = "".join(f'<th class="text">{t}</th>' for t in ("suite", "clips", "encoder", "tap")) + "".join(
        f'<th class="num">{html.escape(t)}</th>' for _, t in COLUMNS) + '<th class="text">flag</th>'
    body = []
    for r in rows:
        cells = "".join(f'<td class="text">{html.escape(str(r[k]))}</td>' for k in ("suite", "clips", "encoder", "tap"))
        cells += "".join(f'<td class="num">{html.escape(_cell(r, k))}</td>' for k, _ in COLUMNS)
        body.append(f'<tr>{cells}<td class="text">{html.escape(_flag(r))}</td></tr>')
    return (f'<h2>Feature diagnostics</h2><p class="meta">{html.escape(NOTE)}</p><div class="wrap">'
            f'<table id="diagnostics"><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table></div>')
