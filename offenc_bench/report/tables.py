"""Entries -> the leaderboard as rows of numbers (``leaderboard.json`` / ``.csv``) and as text (``.md``).

:func:`flat_rows` gives one dict of plain numbers per entry (NaN and "never" become ``None``); JSON holds
exactly those rows, CSV the same columns, and the Markdown and HTML cells are those numbers formatted by
:data:`DISPLAY`. Every file carries the metadata block: the rules, the settings, the inputs and
whatever was accepted under ``--allow-mixed``.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

from offenc_bench.report.aggregate import Entry, Interval, Settings, baseline_names, rules
from offenc_bench.report.diagnostics_table import diagnostics_markdown
from offenc_bench.report.load import Issue, RunResult
from offenc_bench.report.markdown_text import md_escape
from offenc_bench.report.probe_table import probe_markdown
from offenc_bench.report.resolution import needed_text, resolution_caption
from offenc_bench.results.checks import SCORE_FIELDS

#: The CARLA names of the evaluation scores, as column titles.
SCORE_TITLES = {
    "score_composed": "driving score",
    "score_route": "route completion",
    "score_penalty": "infraction penalty",
}


def _number(value: float | None) -> float | None:
    if value is None or (isinstance(value, float) and (math.isnan(value) or math.isinf(value))):
        return None
    return float(value)


def _put(row: dict[str, Any], key: str, interval: Interval | None) -> None:
    row[key] = _number(interval.value) if interval else None
    row[f"{key}_low"] = _number(interval.low) if interval else None
    row[f"{key}_high"] = _number(interval.high) if interval else None


def has_records(entries: Sequence[Entry]) -> bool:
    return any(e.records for e in entries)


def probe_keys(entries: Sequence[Entry]) -> list[str]:
    """Probe columns present in any entry: taps first (proj, fmap, ...), then tap.target values."""
    keys = {k for e in entries for k in e.probe}
    taps = sorted((k for k in keys if "." not in k), key=lambda k: (k != "proj", k != "fmap", k))
    return taps + sorted(k for k in keys if "." in k)


def flat_rows(entries: Sequence[Entry]) -> list[dict[str, Any]]:
    """One dict of plain values per entry; the columns depend on what the results hold (records, probes)."""
    records, probes = has_records(entries), probe_keys(entries)
    rows = []
    for e in entries:
        row: dict[str, Any] = {
            "suite": e.suite,
            "encoder": e.encoder,
            "head": e.head,
            "control": e.control,
            "unverified_runs": e.unverified,
            "seeds": len(e.seeds),
            "seed_list": " ".join(str(s) for s in e.seeds),
            "episodes": e.episodes,
            "reward_first": _number(e.first["reward"]),
            "reward": _number(e.last["reward"]),
            "steps": _number(e.last["steps"]),
            "lane_invasions": _number(e.last["lane_invasions"]),
            "collisions": _number(e.last["collisions"]),
            "episodes_to_threshold": _number(e.to_threshold),
            "threshold_reached_seeds": e.reached,
        }
        _put(row, "reward_iqm", e.reward_iqm)
        _put(row, "auc", e.auc)
        row["vs"] = e.baseline
        _put(row, "p_improvement", e.improvement)
        if records:
            row["records"] = e.records
            for name in SCORE_FIELDS:
                _put(row, f"{name}_iqm", e.scores.get(name))
        for key in probes:
            row[f"probe_{key.replace('.', '_')}"] = _number(e.probe.get(key))
        row["identical_curves"] = " ".join(e.identical_to) or None
        rows.append(row)
    return rows


# ------------------------------------------------------------------------------------- display cells


def fmt(value: float | None, digits: int = 2) -> str:
    """A number for a cell; ``n/a`` for a missing one."""
    return "n/a" if value is None else f"{value:.{digits}f}"


def fmt_interval(row: dict[str, Any], key: str, digits: int = 2) -> str:
    """``value [low, high]``, or just the value when there is no interval."""
    value, low, high = row.get(key), row.get(f"{key}_low"), row.get(f"{key}_high")
    if value is None:
        return "n/a"
    if low is None or high is None:
        return fmt(value, digits)
    return f"{value:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def pair_cell(pair: dict[str, Any]) -> str:
    """``p [low, high]`` of one P(X > Y) pair (NaN bounds: no interval)."""
    return fmt_interval(
        {"v": _number(pair["p"]), "v_low": _number(pair["low"]), "v_high": _number(pair["high"])}, "v"
    )


@dataclass(frozen=True)
class Column:
    """A displayed column: its title, its cell text and the value it sorts by (``None`` sorts last)."""

    title: str
    cell: Callable[[dict[str, Any]], str]
    sort: Callable[[dict[str, Any]], float | str | None]
    numeric: bool = True


def _plain(key: str, digits: int = 2) -> Column:
    return Column(key, lambda r: fmt(r[key], digits), lambda r: r[key])


def _encoder_cell(row: dict[str, Any]) -> str:
    """The encoder as a table shows it: a control says so, and so do runs no digest protects."""
    text = f"{row['encoder']} (control)" if row.get("control") else row["encoder"]
    if row.get("unverified_runs"):
        text += f" (unverified: {row['unverified_runs']} schema-1 run{'s' if row['unverified_runs'] != 1 else ''})"
    return text


def display_columns(rows: Sequence[dict[str, Any]], settings: Settings) -> list[Column]:
    """The Markdown/HTML columns for these rows (records and probe columns only when present)."""
    pct = f"{settings.confidence:.0%}"
    # One suite: its name is in the title, not in every row (mixed reports keep the column).
    suite = [Column("suite", lambda r: r["suite"], lambda r: r["suite"], numeric=False)]
    columns = [
        *(suite if len({r["suite"] for r in rows}) > 1 else []),
        Column("encoder", _encoder_cell, lambda r: r["encoder"], numeric=False),
        Column("head", lambda r: r["head"], lambda r: r["head"], numeric=False),
        Column("seeds", lambda r: str(r["seeds"]), lambda r: r["seeds"]),
        Column("episodes", lambda r: str(r["episodes"]), lambda r: r["episodes"]),
        Column("reward (first)", lambda r: fmt(r["reward_first"]), lambda r: r["reward_first"]),
        Column("reward", lambda r: fmt(r["reward"]), lambda r: r["reward"]),
        Column("steps", lambda r: fmt(r["steps"], 1), lambda r: r["steps"]),
        Column("lane invasions", lambda r: fmt(r["lane_invasions"]), lambda r: r["lane_invasions"]),
        Column("collisions", lambda r: fmt(r["collisions"]), lambda r: r["collisions"]),
        Column(
            f"episodes to reward >= {settings.threshold:g}",
            lambda r: "never" if r["episodes_to_threshold"] is None else f"{r['episodes_to_threshold']:.0f}",
            lambda r: r["episodes_to_threshold"],
        ),
        *([Column(f"AUC random=0 state=1 [{pct} CI]", lambda r: fmt_interval(r, "auc"), lambda r: r["auc"])]
          if any(r.get("auc") is not None for r in rows) else []),
        Column(f"reward IQM [{pct} CI]", lambda r: fmt_interval(r, "reward_iqm"), lambda r: r["reward_iqm"]),
        Column("vs", lambda r: r["vs"] or "", lambda r: r["vs"] or None, numeric=False),
        Column(
            f"P(> vs) [{pct} CI]", lambda r: fmt_interval(r, "p_improvement"), lambda r: r["p_improvement"]
        ),
    ]
    if rows and "records" in rows[0]:
        for name in ("score_composed", "score_route", "score_penalty"):
            digits = 3 if name == "score_penalty" else 1
            columns.append(
                Column(
                    f"{SCORE_TITLES[name]} IQM [{pct} CI]",
                    lambda r, k=f"{name}_iqm", d=digits: fmt_interval(r, k, d),
                    lambda r, k=f"{name}_iqm": r[k],
                )
            )
    if any(r.get("identical_curves") for r in rows):
        columns.append(Column(
            "flag", lambda r: f"IDENTICAL CURVES to {r['identical_curves']}" if r.get("identical_curves") else "",
            lambda r: r.get("identical_curves"), numeric=False,
        ))
    # Mean R^2 over targets per tap; the per-target values are in the CSV and JSON.
    for key in (k for k in (rows[0] if rows else {}) if k.startswith("probe_") and k.count("_") == 1):
        title = f"probe R^2 {key.removeprefix('probe_')}"
        columns.append(Column(title, lambda r, k=key: probe_cell(r, k), lambda r, k=key: r[k]))
    return columns


def probe_cell(row: dict[str, Any], key: str) -> str:
    """A tap's mean probe R^2: ``mean`` when the probe predicted every counted target by its training mean
    (no number of the mean predictor is shown as an encoder's), else the mean with how many of its targets
    scored the mean predictor's 0 (see :func:`offenc_bench.results.probe_values.probe_values`)."""
    value, mean = row.get(key), row.get(f"{key}_mean") or 0
    if value is None:
        return "n/a"
    counted = row.get(f"{key}_counted")
    if mean and counted and mean >= counted:
        return "mean"
    return fmt(value, 3) + (f" ({mean:g} mean)" if mean else "")


# ------------------------------------------------------------------------------------------ metadata


def metadata(runs: Sequence[RunResult], settings: Settings, issues: Sequence[Issue]) -> dict[str, Any]:
    """What a reader needs to recompute the tables: rules, settings, inputs, machines, accepted issues."""
    import importlib.metadata as md

    try:
        version = md.version("offenc-bench")
    except md.PackageNotFoundError:
        version = "unknown"
    inputs = [
        {
            "file": str(r.file),
            "run_id": r.data.get("run_id"),
            "suite": r.suite_key,
            "encoder": r.encoder_label,
            "head": r.head_label,
            "seed": r.seed,
            "schema_version": r.schema_version,
            "git_commit": (r.data.get("provenance") or {}).get("git_commit"),
            "platform": (r.data.get("provenance") or {}).get("platform"),
        }
        for r in runs
    ]
    return {
        "generated_by": f"offenc-bench {version}",
        "schema_versions": sorted({r.schema_version for r in runs}),
        "suites": sorted({r.suite_key for r in runs}),
        "machines": sorted({str(i["platform"]) for i in inputs}),
        "git_commits": sorted({str(i["git_commit"]) for i in inputs}),
        "settings": {
            "threshold": settings.threshold,
            "confidence": settings.confidence,
            "bootstrap_resamples": settings.resamples,
            "bootstrap_seed": settings.seed,
            "window": settings.window,
            "baselines": baseline_names(runs),
        },
        "rules": rules(settings, baseline_names(runs)),
        "accepted_issues": [{"kind": i.kind, "message": i.message} for i in issues],
        "inputs": inputs,
    }


# --------------------------------------------------------------------------------------------- files


def _json_safe(value: Any) -> Any:
    if isinstance(value, float):
        return _number(value)
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    return value


def to_json(rows: Sequence[dict[str, Any]], meta: dict[str, Any], pairs: Sequence[dict[str, Any]],
            head_pairs: Sequence[dict[str, Any]]) -> str:
    """``leaderboard.json``: metadata, the column keys, the rows and every pairwise P(improvement), between
    encoders of one head (``x``, ``y``: encoders) and between heads of one encoder (``x``, ``y``: heads)."""
    document = {
        "metadata": meta,
        "columns": list(rows[0]) if rows else [],
        "rows": list(rows),
        "probability_of_improvement": list(pairs),
        "head_probability_of_improvement": list(head_pairs),
    }
    return json.dumps(_json_safe(document), indent=2, allow_nan=False) + "\n"


def to_csv(rows: Sequence[dict[str, Any]], meta: dict[str, Any]) -> str:
    """``leaderboard.csv``: ``#`` comment lines with the rules and settings, then a header and the rows
    (read it with ``pandas.read_csv(path, comment="#")``)."""
    buffer = io.StringIO()
    for name, text in meta["rules"].items():
        buffer.write(f"# rule {name}: {text}\n")
    buffer.write(f"# settings: {json.dumps(meta['settings'])}\n")
    for issue in meta["accepted_issues"]:
        buffer.write(f"# accepted under --allow-mixed ({issue['kind']}): {issue['message']}\n")
    buffer.write(f"# inputs: {len(meta['inputs'])} result files ({meta['generated_by']})\n")
    if rows:
        writer = csv.DictWriter(buffer, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if v is None else csv_cell(v) for k, v in row.items()})
    return buffer.getvalue()




#: A spreadsheet evaluates a cell that starts with one of these as a formula.
_FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")


def csv_cell(value: Any) -> Any:
    """``value`` as a CSV cell no spreadsheet evaluates: text starting like a formula (``=``, ``+``, ``-``,
    ``@``, tab, CR) gets a leading ``'``; numbers (``-3.2``) stay numbers."""
    if not isinstance(value, str) or not value.startswith(_FORMULA_STARTS):
        return value
    try:
        float(value)
    except ValueError:
        return "'" + value
    return value


def markdown_table(rows: Sequence[dict[str, Any]], columns: Sequence[Column]) -> list[str]:
    lines = [
        "| " + " | ".join(md_escape(c.title) for c in columns) + " |",
        "|" + "|".join("---:" if c.numeric else "---" for c in columns) + "|",
    ]
    lines += ["| " + " | ".join(md_escape(c.cell(r)) for c in columns) + " |" for r in rows]
    return lines


def improvement_matrices(
    pairs: Sequence[dict[str, Any]], within: str = "head"
) -> list[tuple[str, list[str], dict[tuple[str, str], dict]]]:
    """Per suite and ``within`` value (a head for encoder pairs, an encoder for head pairs): (title, the
    compared names, {(x, y): pair}) for the P(X > Y) matrices."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for pair in pairs:
        groups.setdefault((pair["suite"], pair[within]), []).append(pair)
    out = []
    for (suite, value), group in sorted(groups.items()):
        names = sorted({p["x"] for p in group} | {p["y"] for p in group})
        out.append((f"{suite}, {within} {value}", names, {(p["x"], p["y"]): p for p in group}))
    return out


def resolution_columns(within: str = "head") -> list[Column]:
    """The columns of a resolution table (its entries: ``offenc_bench.report.resolution.resolution_rows``)."""
    return [
        *(Column(key, lambda e, key=key: e[key], lambda e: None, numeric=False)
          for key in ("suite", within, "better", "worse")),
        Column("P(better > worse) [CI]", pair_cell, lambda e: e["p"]),
        Column("seeds", lambda e: str(e["seeds"]), lambda e: e["seeds"]),
        Column("to resolve", needed_text, lambda e: e["seeds_needed"], numeric=False),
    ]


class Comparison(NamedTuple):
    """One kind of pairwise comparison of the report: rows that share ``within`` compared on ``compared``."""

    within: str  #: what the two rows of a pair share ("head" or "encoder")
    compared: str  #: what they differ in
    matrices_title: str  #: the heading of its P(improvement) matrices
    resolution_title: str  #: the heading of its resolution table
    key: str  #: the metadata key of its resolution rows


#: Encoder pairs (``pairwise_improvements``) and head pairs (``pairwise_head_improvements``), in the order
#: the page shows them and the order of the ``(pairs, head_pairs)`` the writers take.
COMPARISONS = (
    Comparison("head", "encoder", "Probability of improvement", "Resolution", "resolution"),
    Comparison("encoder", "head", "Probability of improvement between heads", "Head resolution",
               "head_resolution"),
)


def resolution_markdown(entries: Sequence[dict[str, Any]], confidence: float, kind: Comparison) -> list[str]:
    """A kind's resolution section: each pair once, resolved or the seeds that would resolve it."""
    if not entries:
        return []
    return [f"## {kind.resolution_title}", "", resolution_caption(confidence, kind.within, entries), "",
            *markdown_table(entries, resolution_columns(kind.within)), ""]


def matrices_caption(kind: Comparison) -> str:
    """The sentence above a kind's P(improvement) matrices."""
    return (f"P(row > column): the chance that a run of the row's {kind.compared} beats a run of the column's, "
            f"with the same {kind.within}, on the same route (see the rules).")


def _matrices_markdown(pairs: Sequence[dict[str, Any]], kind: Comparison) -> list[str]:
    matrices = improvement_matrices(pairs, kind.within)
    if not matrices:
        return []
    lines = [f"## {kind.matrices_title}", "", matrices_caption(kind), ""]
    for title, names, table in matrices:
        lines += [
            f"### {md_escape(title)}",
            "",
            "| P(row > column) | " + " | ".join(md_escape(n) for n in names) + " |",
            "|---|" + "|".join("---:" for _ in names) + "|",
        ]
        for x in names:
            cells = ["-" if x == y else pair_cell(table[(x, y)]) for y in names]
            lines.append(f"| {md_escape(x)} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def to_markdown(
    rows: Sequence[dict[str, Any]],
    columns: Sequence[Column],
    meta: dict[str, Any],
    pairs: Sequence[dict[str, Any]],
    head_pairs: Sequence[dict[str, Any]],
) -> str:
    """``leaderboard.md``: the table, the rules it was built with, the P(improvement) matrices between
    encoders (``pairs``) and between heads (``head_pairs``) with their resolution tables, inputs."""
    lines = [
        "# Leaderboard",
        "",
        f"{len(meta['inputs'])} runs of suite(s) {', '.join(meta['suites'])}; result schema version(s) "
        f"{', '.join(str(v) for v in meta['schema_versions'])}; {meta['generated_by']}.",
        "",
    ]
    for verdict in meta.get("verdicts") or []:
        mark = {True: "Valid board", False: "**Board not valid**", None: "Validity unknown"}[verdict["valid"]]
        lines += [f"{mark}: {md_escape(verdict['text'])}", ""]
    if meta.get("warnings"):
        lines += ["**Warning: these rows do not measure what their names say:**", ""]
        lines += [f"- {md_escape(w)}" for w in meta["warnings"]] + [""]
    if meta["accepted_issues"]:
        lines += ["**Mixed input, accepted with --allow-mixed:**", ""]
        lines += [f"- {md_escape(i['message'])}" for i in meta["accepted_issues"]] + [""]
    if any(r.get("unverified_runs") for r in rows):
        lines += ["Rows marked *unverified* hold schema-1 results, which carry no content digest: an edit to "
                  "them cannot be detected. Rerun those runs to verify them.", ""]
    lines += markdown_table(rows, columns) + [""]
    lines += probe_markdown(meta.get("probe_table") or [], meta.get("probe_units"))
    lines += diagnostics_markdown(meta.get("diagnostics_table") or [])
    lines += ["## Rules", ""]
    lines += [f"- **{name.replace('_', ' ')}**: {text}" for name, text in meta["rules"].items()]
    lines += ["", f"Settings: `{json.dumps(meta['settings'])}`", ""]
    for kind, group in zip(COMPARISONS, (pairs, head_pairs), strict=True):
        lines += _matrices_markdown(group, kind)
        lines += resolution_markdown(meta.get(kind.key) or [], meta["settings"]["confidence"], kind)
    lines += [
        "## Inputs",
        "",
        f"Machines: {', '.join(meta['machines'])}. Commits: {', '.join(meta['git_commits'])}.",
        "",
        "| suite | encoder | head | seed | schema | file |",
        "|---|---|---|---:|---:|---|",
    ]
    lines += [
        "| " + " | ".join(md_escape(i[k]) for k in ("suite", "encoder", "head", "seed", "schema_version", "file")) + " |"
        for i in meta["inputs"]
    ]
    return "\n".join(lines) + "\n"
