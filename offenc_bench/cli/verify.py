"""``offenc-bench verify``: run the packaged verify suite and compare it with the shipped reference numbers."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from rich.markup import escape

from offenc_bench.cli.common import console
from offenc_bench.plugins import PluginRegistry
from offenc_bench.suite.load import load_suite
from offenc_bench.usage import UsageError


def add_parser(commands: Any) -> None:
    """``offenc-bench verify``'s arguments."""
    parser = commands.add_parser(
        "verify", help="check this install: run a small fixed suite and compare it with the shipped reference",
        description="Run the packaged verify suite (random avg2d_s and the state control on the quick suite's "
                    "env, about a minute on 2 cores) into --out, read its results back through the report's "
                    "checks and compare each run's episodes, reward curve, events and route records with the "
                    "reference numbers shipped in the package, within the tolerances written there. Exit 0 on "
                    "PASS, 1 on FAIL. Finished runs in --out are reused, so a result file edited by hand fails.")
    parser.add_argument("--out", type=Path, default=Path("runs/verify"), help="results directory "
                        "(default: runs/verify)")
    parser.add_argument("--reference", type=Path, default=None,
                        help="reference numbers to compare with (default: the packaged reference.json)")
    parser.add_argument("--write-reference", type=Path, default=None, metavar="FILE",
                        help="write the reference from these results instead of comparing (maintainers)")


def command(registry: PluginRegistry, args: argparse.Namespace) -> int:
    from offenc_bench.report.load import ReportError
    from offenc_bench.results.document import process_commit
    from offenc_bench.run.execution.suite_runner import run_suite
    from offenc_bench.run.identity import write_atomic
    from offenc_bench.run.tools.verify import (
        SUITE_RESOURCE,
        compare,
        exact_runs,
        format_checks,
        load_reference,
        load_results,
        packaged,
        reference_document,
        run_key,
        run_numbers,
    )

    suite = load_suite(packaged(SUITE_RESOURCE), (), registry)
    try:
        run_suite(suite, registry, args.out, report=False)  # finished runs are reread, digest checked
        results = load_results(args.out / suite.config.suite)
        measured = {run_key(r): run_numbers(r) for r in results}
    except (ReportError, ValueError) as err:
        console.print(f"[red]verify: FAIL[/]: {escape(str(err))}", highlight=False)
        return 1
    if args.write_reference is not None:
        write_atomic(args.write_reference, json.dumps(reference_document(measured, process_commit(), exact_runs(results)), indent=2) + "\n")
        print(f"wrote the verify reference of {len(measured)} runs to {args.write_reference}")
        return 0
    try:
        reference = load_reference(args.reference)
    except ValueError as err:
        raise UsageError(str(err)) from None
    checks = compare(reference, measured)
    for line in format_checks(checks):
        print(line)
    failed = [c for c in checks if not c.passed]
    source = f"reference of commit {reference.get('commit') or 'unknown'}"
    if failed:
        console.print(f"[red]verify: FAIL[/]: {len(failed)} of {len(checks)} numbers differ from the {source} "
                      "beyond their tolerance (lines marked FAIL)", highlight=False)
        return 1
    exact = sum(c.tolerance == "exact" for c in checks)
    equal = sum(c.reference == c.measured for c in checks)
    how = ("every one equal to it: this install computes the reference's path" if equal == len(checks) else
           f"{equal} equal to it, {len(checks) - equal} not (another CPU type rounds floats differently and "
           "takes another path, which the tolerances absorb)")
    console.print(f"[green]verify: PASS[/]: {len(checks)} numbers match the {source} ({exact} exactly, the "
                  f"state control's; the others within tolerance); {how}", highlight=False)
    return 0
