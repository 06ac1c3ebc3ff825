"""Build a report folder from result files: load, aggregate, tables, figures, page, in that order."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from offenc_bench.report.aggregate import (
    Entry,
    Settings,
    Verdict,
    board_verdicts,
    build_entries,
    identical_curve_warnings,
    pairwise_head_improvements,
    pairwise_improvements,
)
from offenc_bench.report.diagnostics_table import diagnostics_rows
from offenc_bench.report.figures import Figure, write_figures
from offenc_bench.report.html import to_html
from offenc_bench.report.load import (  # noqa: F401 - re-exported: the report's public entry points
    Issue,
    ReportError,
    load_runs,
    read_result,
)
from offenc_bench.results.checks import SUPPORTED_SCHEMA_VERSIONS, check_result  # noqa: F401 - re-exported
from offenc_bench.report.probe_table import probe_rows, probe_units
from offenc_bench.report.resolution import resolution_rows
from offenc_bench.report.tables import (
    COMPARISONS,
    display_columns,
    flat_rows,
    metadata,
    to_csv,
    to_json,
    to_markdown,
)
from offenc_bench.results.layout import write_atomic

__all__ = [
    "SUPPORTED_SCHEMA_VERSIONS",
    "Report",
    "ReportError",
    "Settings",
    "build_report",
    "check_result",
    "read_result",
]

FIGURES_DIR = "figures"


@dataclass
class Report:
    """What :func:`build_report` wrote: the files, the entries and the issues accepted under allow_mixed."""

    out: Path
    files: list[Path]
    entries: list[Entry]
    figures: list[Figure]
    issues: list[Issue]
    warnings: list[str]  # rows that do not measure what their names say (identical curves)
    verdicts: list[Verdict]  # per suite: can the board rank at its budget (the state control's rule)
    rows: list[dict]  # the table's rows (flat_rows), in the table's order
    columns: list  # the table's columns (display_columns)


def build_report(
    paths: Iterable[Path], out: Path, allow_mixed: bool = False, settings: Settings | None = None,
    shown_as: tuple[Path, Path] | None = None,
) -> Report:
    """Read the results under ``paths`` and write the report into ``out``.

    ``paths`` are run directories, suite output directories or ``result.json`` files (directories are
    searched recursively). Writes ``leaderboard.md``, ``leaderboard.csv``, ``leaderboard.json``,
    ``index.html`` and ``figures/*.png|svg``. Raises :class:`ReportError` naming the file for a result
    it cannot trust, and listing which runs differ and how for runs that do not belong in one table
    (unless ``allow_mixed``). ``shown_as=(staged, final)``: a report built in a staging copy names its input
    files as they will be once the copy is moved to ``final``.
    """
    settings = settings or Settings()
    loaded = load_runs(paths, allow_mixed=allow_mixed)
    entries = build_entries(loaded.runs, settings)
    rows = flat_rows(entries)
    columns = display_columns(rows, settings)
    meta = metadata(loaded.runs, settings, loaded.issues)
    if shown_as is not None:
        staged, final = (str(p) for p in shown_as)
        for item in meta["inputs"]:
            if item["file"].startswith(staged + "/"):
                item["file"] = final + item["file"][len(staged):]
    meta["warnings"] = identical_curve_warnings(entries)
    verdicts = board_verdicts(entries, settings)
    meta["verdicts"] = [{"suite": v.suite, "valid": v.valid, "text": v.text} for v in verdicts]
    meta["probe_table"], meta["probe_units"] = probe_rows(entries), probe_units(entries)
    meta["diagnostics_table"] = diagnostics_rows(entries)
    pairs, head_pairs = pairwise_improvements(entries, settings), pairwise_head_improvements(entries, settings)
    for kind, group in zip(COMPARISONS, (pairs, head_pairs), strict=True):
        meta[kind.key] = resolution_rows(group, rows, within=kind.within)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    figures = write_figures(entries, out / FIGURES_DIR, settings)
    outputs = {
        "leaderboard.md": to_markdown(rows, columns, meta, pairs, head_pairs),
        "leaderboard.csv": to_csv(rows, meta),
        "leaderboard.json": to_json(rows, meta, pairs, head_pairs),
        "index.html": to_html(rows, columns, meta, pairs, figures, head_pairs),
    }
    files = []
    for name, text in outputs.items():
        write_atomic(out / name, text)
        (out / name).chmod(0o644)  # atomic writes create 0600 files; a report is meant to be shared
        files.append(out / name)
    files += [path for figure in figures for path in (figure.png, figure.svg)]
    return Report(out=out, files=files, entries=entries, figures=figures, issues=loaded.issues,
                  warnings=meta["warnings"], verdicts=verdicts, rows=rows, columns=columns)
