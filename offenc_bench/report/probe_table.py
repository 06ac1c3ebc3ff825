"""The linear-probe table: each encoder's held-out R^2 per feature tap and target with its bootstrap
interval, between the two reference rows of the same clips (the backbone trained on the targets above,
raw pixels below; :mod:`offenc_bench.run.probe.references`).

A probe belongs to an encoder, not to a head: every run of a frozen encoder carries the same one (the
harness caches it), so a row is one suite x encoder x tap. Where an encoder's runs carry different probes
(``e2e``, whose encoder each run trains), the row gives the median over its distinct probes of the R^2
and of each interval bound. A target whose chosen ridge strength is an end of the grid is marked
(``ridge max``: the probe predicts about the training mean; ``ridge min``: the grid may stop short).
"""

from __future__ import annotations

import html
import json
from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np

from offenc_bench.report.aggregate import Entry
from offenc_bench.report.markdown_text import md_escape

#: Reference rows: the key under ``probe.references`` -> the row's name and its place (0 top, 2 bottom).
REFERENCES = {"supervised": ("supervised (reference)", 0), "pixels": ("pixels (reference)", 2)}
EDGE_MARKS = {"largest-some": "mean in some probes", "smallest": "ridge min"}
#: The largest ridge strength of the grid probes without ``ridge_at_edge`` were chosen from.
LEGACY_LARGEST_RIDGE = 1e4


def _median(values: Sequence[float]) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else None


def _row(suite: str, name: str, tap: str, kind: str, probes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One table row from the probes (result ``probe`` entries, or reference entries) it summarises."""
    row: dict[str, Any] = {"suite": suite, "row": name, "tap": tap, "kind": kind, "probes": len(probes)}
    targets = [t for t in probes[0]["r2"][tap] if t != "ridge"]
    for target in targets:
        # a probe that predicted this target by its training mean gives no number; the row's median is over
        # the others, and with none left the cell reads "mean"
        numbered = [p for p in probes if _edge(p, tap, target) != "largest"]
        cis = [(p.get("ci") or {}).get(tap, {}).get(target) for p in numbered]
        row[target] = _median([p["r2"][tap].get(target) for p in numbered])
        row[f"{target}_low"] = _median([c[0] if c else None for c in cis])
        row[f"{target}_high"] = _median([c[1] if c else None for c in cis])
        edges = {_edge(p, tap, target) for p in probes} - {None}
        if numbered and "largest" in edges:
            edges = (edges - {"largest"}) | {"largest-some"}
        row[f"{target}_edge"] = " ".join(sorted(edges)) or None
        if not numbered:
            row[f"{target}_mean"] = True
    return row


def _edge(probe: dict[str, Any], tap: str, target: str) -> str | None:
    """Which end of the ridge grid the target's penalty sits at, if any. Probes written before
    ``ridge_at_edge`` chose one penalty for all targets: at the old grid's largest (1e4), all of them."""
    if "ridge_at_edge" in probe:
        return (probe["ridge_at_edge"] or {}).get(tap, {}).get(target)
    return "largest" if probe["r2"][tap].get("ridge", 0) >= LEGACY_LARGEST_RIDGE else None


def _distinct(probes: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    unique = {json.dumps(p, sort_keys=True): p for p in probes}
    return list(unique.values())


def probe_rows(entries: Sequence[Entry]) -> list[dict[str, Any]]:
    """The table's rows (plain values): per suite, the supervised reference, the encoders by mean R^2
    (best first) and the pixel reference, each per tap, with R^2, ``_low``/``_high`` bounds and ``_edge``
    per target. Empty when no result has a probe."""
    rows: list[dict[str, Any]] = []
    for suite in sorted({e.suite for e in entries}):
        for clips in CLIPS:
            by_encoder: dict[str, list[dict[str, Any]]] = {}
            for entry in (e for e in entries if e.suite == suite):
                found = [probe for r in entry.runs if (probe := probe_of(r.probe, clips))]
                if found:
                    by_encoder.setdefault(entry.encoder, []).extend(found)
            made = _suite_rows(suite, by_encoder)
            for row in made:
                row["clips"] = clips
            rows += made
    return rows


#: The two probes a result may carry, in table order: on clips of the suite's own env, and on held-out
#: corpus videos of unseen looks (a result without an in-domain probe has only the latter).
CLIPS = ("in-domain", "transfer")


def probe_of(probe: dict[str, Any] | None, clips: str) -> dict[str, Any] | None:
    """A result's ``in-domain`` or ``transfer`` probe: the result's ``probe`` is the in-domain one when its
    ``kind`` says so (the transfer one then under ``transfer``), else the transfer one."""
    if not probe:
        return None
    in_domain = probe.get("kind") == "in_domain"
    if clips == "in-domain":
        return probe if in_domain else None
    return probe.get("transfer") if in_domain else probe


def _suite_rows(suite: str, by_encoder: dict[str, list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """One suite's rows for one kind of probe: references above and below the encoders."""
    # reference key -> its distinct values -> (the value, how many runs of each encoder carry it)
    references: dict[str, dict[str, tuple[dict[str, Any], Counter[str]]]] = {}
    encoder_rows = []
    for encoder, probes in sorted(by_encoder.items()):
        probes = _distinct([{k: v for k, v in p.items() if k not in ("references", "transfer")} for p in probes])
        if not probes:
            continue
        for p in by_encoder[encoder]:
            for key, reference in (p.get("references") or {}).items():
                if "r2" not in reference:  # the untrained backbone: feature diagnostics only, no probe row
                    continue
                found = references.setdefault(key, {})
                found.setdefault(json.dumps(reference, sort_keys=True), (reference, Counter()))[1][encoder] += 1
        taps = sorted({tap for p in probes for tap in p["r2"]}, key=lambda t: (t != "proj", t))
        encoder_rows += [_row(suite, encoder, tap, "encoder", [p for p in probes if tap in p["r2"]])
                         for tap in taps]
    counted = next((p.get("targets") for ps in by_encoder.values() for p in ps if p.get("targets")), None)
    encoder_rows.sort(key=lambda r: -np.mean([v for k, v in r.items() if k in _targets(r) and v is not None
                                              and (counted is None or k in counted)] or [-np.inf]))
    top, bottom = [], []
    for key, found in references.items():
        name, place = REFERENCES.get(key, (f"{key} (reference)", 2))
        rows_of_reference = list(found.values())
        for (reference, _), label in zip(rows_of_reference, _reference_labels(rows_of_reference)):
            made = [_row(suite, name + label, tap, "reference", [reference]) for tap in reference["r2"]]
            (top if place == 0 else bottom).extend(made)
    for row in top + encoder_rows + bottom:
        row["counted"] = counted
    return top + encoder_rows + bottom


def _reference_labels(rows: Sequence[tuple[dict[str, Any], Counter[str]]]) -> list[str]:
    """Suffixes telling apart the rows of one reference, each given as (its value, encoder -> the runs that
    carry it): none for a single row; the backbone's width where widths differ (" w16"); else the encoders
    where each encoder's runs carry one row ("(for byol, moco)"); else, when one encoder's runs carry several
    (e.g. its seeds probed on two renders of one corpus), the runs per encoder ("(for moco: 12 runs)",
    "(for byol: 18 runs, moco: 6 runs)")."""
    if len(rows) < 2:
        return [""] * len(rows)
    widths = {reference.get("width") for reference, _ in rows}
    width_labels = [f" w{reference['width']}" if len(widths) > 1 and "width" in reference else None
                    for reference, _ in rows]
    carriers = [runs for _, runs in rows]
    if sum(len(runs) for runs in carriers) == len(set().union(*carriers)):
        by_runs = [f" (for {', '.join(sorted(runs))})" for runs in carriers]
    else:
        by_runs = [" (for " + ", ".join(f"{encoder}: {n} run{'s' * (n != 1)}"
                                        for encoder, n in sorted(runs.items())) + ")" for runs in carriers]
    return [width or runs for width, runs in zip(width_labels, by_runs, strict=True)]


def _targets(row: dict[str, Any]) -> list[str]:
    return [k for k in row if f"{k}_low" in row]


def _cell(row: dict[str, Any], target: str) -> str:
    """``R^2 [low, high]``; ``mean`` alone where the probe predicted the training mean (its number is the
    mean predictor's, never shown as an encoder's); ``(ridge min)`` marks the grid's other end."""
    if row.get(f"{target}_mean"):
        return "mean"
    value, low, high = row.get(target), row.get(f"{target}_low"), row.get(f"{target}_high")
    if value is None:
        return "n/a"
    edges = (row.get(f"{target}_edge") or "").split()
    text = f"{value:.3f}" if low is None or high is None else f"{value:.3f} [{low:.3f}, {high:.3f}]"
    return text + "".join(f" ({EDGE_MARKS.get(e, e)})" for e in edges)


def _header(rows: Sequence[dict[str, Any]], units: dict[str, str]) -> tuple[list[str], list[str]]:
    targets = _targets(rows[0])
    counted = rows[0].get("counted")
    titles = [(f"{t.replace('_', ' ')} ({units[t]})" if t in units else t.replace("_", " "))
              + (" (not counted)" if counted is not None and t not in counted else "") for t in targets]
    return targets, titles


_NOTE = ("Held-out R^2 [95% bootstrap interval over the held-out videos] per feature tap and target (unit in "
         "brackets), {references} "
         "mean: the penalty chosen for that target is the grid's largest, so the probe predicts the training "
         "mean and its R^2 says nothing about the features (no number is shown); (mean in some probes): some of "
         "the row's probes did so, and the number is the median of the others; (ridge min): the grid's smallest. In-domain rows probe clips of the suite's "
         "own env (held-out episodes); transfer rows, held-out corpus videos of looks never seen in training. "
         "Targets marked (not counted) are left out of the mean R^2 columns of the leaderboard by the suite's "
         "probe.targets (its header says why).")
_BOTH = ("between two reference rows on the same clips: the backbone trained on the targets (above) and raw "
         "pixels (below); an encoder reads as well as its row sits between them.")
_PIXELS = ("beside the raw-pixel reference row on the same clips (below; no backbone was trained on the targets: "
           "the suite's probe.supervised_steps is 0); an encoder's features should read more than the pixels do.")


def probe_note(rows: Sequence[dict[str, Any]]) -> str:
    """The table's caption, naming the reference rows it has."""
    supervised = any(r["kind"] == "reference" and r["row"].startswith(REFERENCES["supervised"][0]) for r in rows)
    return _NOTE.format(references=_BOTH if supervised else _PIXELS)


def probe_markdown(rows: Sequence[dict[str, Any]], units: dict[str, str] | None = None) -> list[str]:
    """``## Linear probe`` and the table, as Markdown lines (none without rows)."""
    if not rows:
        return []
    targets, titles = _header(rows, units or {})
    suites = len({r["suite"] for r in rows}) > 1
    both = len({r.get("clips") for r in rows}) > 1
    head = ["suite"] * suites + ["clips"] * both + ["row", "tap", *titles]
    lines = ["## Linear probe", "", probe_note(rows), "", "| " + " | ".join(head) + " |",
             "|" + "|".join(["---"] * (len(head) - len(titles)) + ["---:"] * len(titles)) + "|"]
    for r in rows:
        name = f"*{r['row']}*" if r["kind"] == "reference" else r["row"]
        cells = [r["suite"]] * suites + [r.get("clips", "")] * both + [name, r["tap"], *(_cell(r, t) for t in targets)]
        lines.append("| " + " | ".join(md_escape(c) for c in cells) + " |")
    return lines + [""]


def probe_html(rows: Sequence[dict[str, Any]], units: dict[str, str] | None = None) -> str:
    """The probe table as an HTML section (empty without rows); reference rows in italics."""
    if not rows:
        return ""
    targets, titles = _header(rows, units or {})
    keys = ("suite", "clips", "row", "tap") if len({r.get("clips") for r in rows}) > 1 else ("suite", "row", "tap")
    head = "".join(f'<th class="text">{html.escape(t)}</th>' for t in keys) + "".join(
        f'<th class="num">{html.escape(t)}</th>' for t in titles)
    body = []
    for r in rows:
        style = ' style="font-style: italic"' if r["kind"] == "reference" else ""
        cells = "".join(f'<td class="text">{html.escape(str(r.get(k, "")))}</td>' for k in keys)
        for target in targets:
            value, _, interval = _cell(r, target).partition(" [")
            rest = f' <span class="ci">[{html.escape(interval)}</span>' if interval else ""
            cells += f'<td class="num">{html.escape(value)}{rest}</td>'
        body.append(f"<tr{style}>{cells}</tr>")
    return (f'<h2>Linear probe</h2><p class="meta">{html.escape(probe_note(rows))}</p>'
            f'<div class="wrap"><table id="probe">'
            f"<thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table></div>")


def probe_units(entries: Sequence[Entry]) -> dict[str, str]:
    """The targets' units as the results' probes record them (the first one that does)."""
    for entry in entries:
        for run in entry.runs:
            if run.probe and run.probe.get("units"):
                return dict(run.probe["units"])
    return {}
