"""``offenc-bench submit RESULTS --leaderboard DIR``: check results against a published board and merge them."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from offenc_bench.plugins import PluginRegistry
from offenc_bench.usage import UsageError


def add_parser(commands: Any) -> None:
    """``offenc-bench submit``'s arguments."""
    parser = commands.add_parser(
        "submit", help="check a third party's results and merge them into a published leaderboard",
        description="Check RESULTS (run directories written by `offenc-bench run`) against the leaderboard "
                    "in --leaderboard: valid and untampered result files, provenance, the same suite (config "
                    "minus encoder, head, seed), all seeds per entry, no run twice. Accepted runs are copied "
                    "into LEADERBOARD/submissions/NAME/ and the leaderboard's report is rebuilt.")
    parser.add_argument("results", type=Path, metavar="RESULTS", help="directory of run directories to submit")
    parser.add_argument("--leaderboard", type=Path, default=Path("leaderboard"),
                        help="the published leaderboard directory (default: leaderboard)")
    parser.add_argument("--name", default=None,
                        help="submission name (default: the RESULTS folder's name)")
    parser.add_argument("--replace", action="store_true", help="replace an earlier submission of this name")
    parser.add_argument("--check-only", action="store_true", help="check, but do not merge")


def command(registry: PluginRegistry, args: argparse.Namespace) -> int:
    from offenc_bench.report.build import ReportError
    from offenc_bench.report.submit import SubmissionError, check_submission, merge_submission

    try:
        submission = check_submission(args.results, args.leaderboard, args.name, args.replace)
        entries = sorted({(r.data["encoder"], r.data["head"]) for r in submission.runs})
        print(f"{args.results}: {len(submission.runs)} runs of {len(entries)} entries pass the checks against "
              f"{len(submission.published)} published runs")
        if args.check_only:
            return 0
        target = merge_submission(submission, args.leaderboard)
    except (SubmissionError, ReportError) as err:  # imported lazily, so main() cannot name them
        raise UsageError(str(err)) from None
    print(f"merged into {target}; report rebuilt in {args.leaderboard} (index.html, leaderboard.md)")
    return 0
