"""``index.html``: the whole report in one file that works offline.

Everything is inline: the CSS, a few lines of JavaScript that sort the table by the clicked column
(numbers as numbers, missing values last either way), and the figures as base64 SVG ``data:`` images
(an ``<img>`` each, so the SVGs' internal ids cannot clash). The page references no URL at all.
"""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Sequence
from typing import Any

from offenc_bench.report.diagnostics_table import diagnostics_html
from offenc_bench.report.figures import Figure
from offenc_bench.report.probe_table import probe_html
from offenc_bench.report.resolution import needed_text, resolution_caption
from offenc_bench.report.tables import (
    COMPARISONS,
    Column,
    Comparison,
    improvement_matrices,
    matrices_caption,
    pair_cell,
)

_CSS = """
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; margin: 24px auto; max-width: 1500px;
       padding: 0 16px; color: #1d2433; }
h1 { font-size: 22px; margin-bottom: 4px; } h2 { font-size: 17px; margin-top: 28px; }
.meta { color: #556; } .issues { background: #fff4e0; border-left: 4px solid #e6a23c; padding: 6px 12px; }
.verdict-valid { background: #e8f6e8; border-left: 4px solid #2e8b57; padding: 6px 12px; }
.warnings { background: #fde8e8; border-left: 4px solid #c0392b; padding: 6px 12px; color: #7b1d1d; }
tr.flagged td { background: #fde8e8; color: #a31515; }
.wrap { overflow-x: auto; }
table { border-collapse: collapse; font-variant-numeric: tabular-nums; }
th, td { padding: 4px 8px; border-bottom: 1px solid #dde1ea; white-space: nowrap; }
td.num, th.num { text-align: right; }
#leaderboard { font-size: 13px; } .ci { color: #667; font-size: 11.5px; }
#leaderboard thead th { background: #eef1f7; cursor: pointer; user-select: none; position: sticky; top: 0; }
#leaderboard thead th:hover { background: #dfe5f2; }
#leaderboard thead th[aria-sort="ascending"]::after { content: " \\25B2"; font-size: 10px; }
#leaderboard thead th[aria-sort="descending"]::after { content: " \\25BC"; font-size: 10px; }
#leaderboard tbody tr:nth-child(even) { background: #f8f9fc; }
figure { margin: 18px 0; } figure img { max-width: 100%; height: auto; border: 1px solid #e3e6ee; }
figcaption { color: #556; font-size: 13px; max-width: 1000px; }
ul.rules li { margin-bottom: 4px; max-width: 1100px; }
"""

# Sorting: numbers compare as numbers; empty data-sort (a missing value) sorts last in both directions.
_JS = """
(function () {
  var table = document.getElementById("leaderboard");
  var heads = table.tHead.rows[0].cells;
  Array.prototype.forEach.call(heads, function (th, column) {
    th.addEventListener("click", function () {
      var ascending = th.getAttribute("aria-sort") !== "ascending";
      Array.prototype.forEach.call(heads, function (h) { h.removeAttribute("aria-sort"); });
      th.setAttribute("aria-sort", ascending ? "ascending" : "descending");
      var numeric = th.dataset.type === "number";
      var body = table.tBodies[0];
      var rows = Array.prototype.slice.call(body.rows);
      rows.sort(function (a, b) {
        var x = a.cells[column].dataset.sort, y = b.cells[column].dataset.sort;
        if (x === "" && y === "") return 0;
        if (x === "") return 1;
        if (y === "") return -1;
        var order = numeric ? parseFloat(x) - parseFloat(y) : x.localeCompare(y);
        return ascending ? order : -order;
      });
      rows.forEach(function (row) { body.appendChild(row); });
    });
  });
})();
"""


def _sort_value(value: Any) -> str:
    return "" if value is None else str(value)


def _cell(text: str) -> str:
    """Cell text, with a confidence interval ``value [low, high]`` set smaller than its value."""
    value, bracket, interval = text.partition(" [")
    if not bracket:
        return html.escape(text)
    return f'{html.escape(value)} <span class="ci">[{html.escape(interval)}</span>'


def table_html(rows: Sequence[dict[str, Any]], columns: Sequence[Column]) -> str:
    """The sortable leaderboard table."""
    head = "".join(
        f'<th class="{"num" if c.numeric else "text"}" data-type="{"number" if c.numeric else "text"}" '
        f'title="click to sort">{html.escape(c.title)}</th>'
        for c in columns
    )
    body = []
    for row in rows:
        cells = "".join(
            f'<td class="{"num" if c.numeric else "text"}" '
            f'data-sort="{html.escape(_sort_value(c.sort(row)))}">'
            f"{_cell(c.cell(row))}</td>"
            for c in columns
        )
        flagged = ' class="flagged"' if row.get("identical_curves") else ""
        body.append(f"<tr{flagged}>{cells}</tr>")
    return (
        f'<div class="wrap"><table id="leaderboard"><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(body)}</tbody></table></div>"
    )


def _figure_html(figure: Figure) -> str:
    data = base64.b64encode(figure.svg.read_bytes()).decode("ascii")
    return (
        f'<figure id="fig-{html.escape(figure.name)}"><img alt="{html.escape(figure.title)}" '
        f'src="data:image/svg+xml;base64,{data}"><figcaption><b>{html.escape(figure.title)}.</b> '
        f"{html.escape(figure.caption)} "
        f"Files: {html.escape(figure.png.name)}, {html.escape(figure.svg.name)}."
        f"</figcaption></figure>"
    )


def _matrices_html(pairs: Sequence[dict[str, Any]], within: str) -> str:
    parts = []
    for title, encoders, table in improvement_matrices(pairs, within):
        head = "".join(f'<th class="num">{html.escape(e)}</th>' for e in encoders)
        rows = []
        for x in encoders:
            cells = "".join(
                '<td class="num">-</td>'
                if x == y
                else f'<td class="num">{_cell(pair_cell(table[(x, y)]))}</td>'
                for y in encoders
            )
            rows.append(f"<tr><th>{html.escape(x)}</th>{cells}</tr>")
        parts.append(
            f'<h3>{html.escape(title)}</h3><table class="poi"><thead><tr><th>P(row &gt; column)</th>'
            f"{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>"
        )
    return "".join(parts)


def _resolution_html(entries: Sequence[dict[str, Any]], confidence: float, kind: Comparison) -> str:
    if not entries:
        return ""
    within, title = kind.within, kind.resolution_title
    body = "".join(
        f"<tr><td>{html.escape(e['suite'])}</td><td>{html.escape(e[within])}</td><td>{html.escape(e['better'])}</td>"
        f"<td>{html.escape(e['worse'])}</td><td class=\"num\">{_cell(pair_cell(e))}</td>"
        f"<td class=\"num\">{e['seeds']}</td><td>{html.escape(needed_text(e))}</td></tr>"
        for e in entries
    )
    return (f"<h2>{html.escape(title)}</h2><p>{html.escape(resolution_caption(confidence, within, entries))}</p><table>"
            f"<thead><tr><th>suite</th><th>{within}</th><th>better</th><th>worse</th>"
            "<th class=\"num\">P(better &gt; worse)</th>"
            f"<th class=\"num\">seeds</th><th>to resolve</th></tr></thead><tbody>{body}</tbody></table>")


def _comparisons_html(pairs: Sequence[dict[str, Any]], head_pairs: Sequence[dict[str, Any]],
                      meta: dict[str, Any]) -> str:
    """The P(improvement) matrices and resolution table of each kind of comparison (see COMPARISONS)."""
    parts = []
    for kind, group in zip(COMPARISONS, (pairs, head_pairs), strict=True):
        matrices = _matrices_html(group, kind.within)
        if matrices:
            parts.append(f"<h2>{html.escape(kind.matrices_title)}</h2><p>{html.escape(matrices_caption(kind))}</p>"
                         f"{matrices}")
        parts.append(_resolution_html(meta.get(kind.key) or [], meta["settings"]["confidence"], kind))
    return "".join(parts)


def to_html(
    rows: Sequence[dict[str, Any]],
    columns: Sequence[Column],
    meta: dict[str, Any],
    pairs: Sequence[dict[str, Any]],
    figures: Sequence[Figure],
    head_pairs: Sequence[dict[str, Any]],
) -> str:
    """The self-contained report page."""
    issues = ""
    for verdict in meta.get("verdicts") or []:
        style = {True: "verdict-valid", False: "warnings", None: "issues"}[verdict["valid"]]
        issues += f'<div class="{style}"><b>Board:</b> {html.escape(verdict["text"])}</div>'
    if meta.get("warnings"):
        items = "".join(f"<li>{html.escape(w)}</li>" for w in meta["warnings"])
        issues += (f'<div class="warnings"><b>Warning: these rows do not measure what their names say:</b>'
                   f"<ul>{items}</ul></div>")
    if meta["accepted_issues"]:
        items = "".join(f"<li>{html.escape(i['message'])}</li>" for i in meta["accepted_issues"])
        issues += f'<div class="issues"><b>Mixed input, accepted with --allow-mixed:</b><ul>{items}</ul></div>'
    rules = "".join(
        f"<li><b>{html.escape(k.replace('_', ' '))}</b>: {html.escape(v)}</li>"
        for k, v in meta["rules"].items()
    )
    inputs = "".join(
        f"<tr><td>{html.escape(str(i['suite']))}</td><td>{html.escape(str(i['encoder']))}</td>"
        f'<td>{html.escape(str(i["head"]))}</td><td class="num">{i["seed"]}</td>'
        f'<td class="num">{i["schema_version"]}</td><td>{html.escape(str(i["file"]))}</td></tr>'
        for i in meta["inputs"]
    )
    title = "offenc-bench leaderboard: " + ", ".join(meta["suites"])
    versions = ", ".join(str(v) for v in meta["schema_versions"])
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{html.escape(title)}</title><style>{_CSS}</style></head>
<body>
<h1>{html.escape(title)}</h1>
<p class="meta">{len(meta["inputs"])} runs; result schema version(s) {versions};
machines: {html.escape(", ".join(meta["machines"]))}; {html.escape(meta["generated_by"])}.
Click a column title to sort.</p>
{issues}
{table_html(rows, columns)}
{probe_html(meta.get("probe_table") or [], meta.get("probe_units"))}
{diagnostics_html(meta.get("diagnostics_table") or [])}
<h2>Figures</h2>
{"".join(_figure_html(f) for f in figures)}
{_comparisons_html(pairs, head_pairs, meta)}
<h2>Rules</h2><ul class="rules">{rules}</ul>
<p class="meta">Settings: <code>{html.escape(json.dumps(meta["settings"]))}</code></p>
<h2>Inputs</h2><details><summary>{len(meta["inputs"])} result files</summary>
<table><thead><tr><th>suite</th><th>encoder</th><th>head</th><th class="num">seed</th>
<th class="num">schema</th>
<th>file</th></tr></thead><tbody>{inputs}</tbody></table></details>
<script>{_JS}</script>
</body></html>
"""
