"""``offenc-bench report RUNS --out DIR``: tables, figures and an offline page from result files."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rich.markup import escape

from offenc_bench.cli.common import console
from offenc_bench.plugins import PluginRegistry
from offenc_bench.usage import UsageError


def add_parser(commands: Any) -> None:
    """``offenc-bench report``'s arguments."""
    parser = commands.add_parser(
        "report", help="build leaderboard tables, figures and an offline HTML page from result files",
        description="Aggregate runs into OUT/leaderboard.md|csv|json, OUT/index.html (one file, works "
                    "offline) and OUT/figures/*.png|svg: the paper's view (median over seeds) and a robust "
                    "one (IQM with stratified-bootstrap CIs, probability of improvement). Runs of different "
                    "suites or schema versions, or with missing seeds, are refused unless --allow-mixed.")
    parser.add_argument("runs", nargs="+", type=Path, metavar="RUNS",
                        help="run directories, suite output directories or result.json files "
                             "(searched recursively)")
    parser.add_argument("--out", type=Path, required=True, help="directory to write the report into")
    parser.add_argument("--allow-mixed", action="store_true",
                        help="put runs of different suites or schema versions, or with missing seeds, in one "
                             "table (the differences are written into the report)")
    parser.add_argument("--threshold", type=float, default=0.0,
                        help="reward the smoothed curve must reach for 'episodes to reward >= T' "
                             "(default: 0)")
    parser.add_argument("--resamples", type=int, default=2000,
                        help="bootstrap resamples for the confidence intervals (default: 2000)")
    parser.add_argument("--seed", type=int, default=0, help="bootstrap random seed (default: 0)")


def command(registry: PluginRegistry, args: argparse.Namespace) -> int:
    from offenc_bench.report.build import ReportError, Settings, build_report

    if args.resamples < 100:
        raise UsageError(f"--resamples {args.resamples}: use at least 100 bootstrap resamples (default 2000)")
    try:
        settings = Settings(threshold=args.threshold, resamples=args.resamples, seed=args.seed)
        report = build_report(args.runs, args.out, allow_mixed=args.allow_mixed, settings=settings)
    except ReportError as err:  # imported lazily (matplotlib), so main() cannot name it
        raise UsageError(str(err)) from None
    for issue in report.issues:
        console.print(f"[yellow]warning:[/] mixed input accepted (--allow-mixed): {escape(issue.message)}",
                      highlight=False)
    for warning in report.warnings:
        console.print(f"[red]warning:[/] {escape(warning)}", highlight=False)
    for verdict in report.verdicts:
        colour = {True: "green", False: "red", None: "yellow"}[verdict.valid]
        console.print(f"[{colour}]board:[/] {escape(verdict.text)}", highlight=False)
    runs = sum(len(e.runs) for e in report.entries)
    print(f"{args.out}: {len(report.entries)} entries from {runs} runs; leaderboard.md, leaderboard.csv, "
          f"leaderboard.json, index.html, {len(report.figures)} figures (PNG + SVG) in {args.out / 'figures'}")
    return 0
