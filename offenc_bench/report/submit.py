"""``offenc-bench submit``: check a third party's results and merge them into a published leaderboard.

A published leaderboard directory (``leaderboard/`` in this repository) holds its own runs under
``runs/``, accepted submissions under ``submissions/<name>/``, and the report built from both (tables,
figures, ``index.html``). A submission is a directory of run directories as ``offenc-bench run`` writes
them (``result.json`` + ``curves.csv`` each; where the folder has ``run``'s ``runs.txt``, only the runs it
lists, the suite as last run). It is accepted only when

* every result passes the report's file checks (schema, content digest, curves and summary agreement);
* it is schema version 2 (it has the CARLA route records) and its provenance names the offenc-bench
  version and the suite file's SHA-256;
* it ran the leaderboard's experiment: the same suite fingerprint (the config minus encoder, head and
  seed: routes, env, episode, reward, algorithm, budget, evaluation, probe) as the published runs;
* every submitted encoder x head has all the seeds the leaderboard's runs have;
* none of its runs is already on the leaderboard (``--replace`` replaces a submission of the same name).

Accepted runs are copied (``result.json`` and ``curves.csv`` only) into ``submissions/<name>/`` and the
report is rebuilt over everything.
"""

from __future__ import annotations

import json
import re
import shutil
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from offenc_bench.content_key import content_key
from offenc_bench.report.load import (
    ReportError,
    RunResult,
    fingerprint_diff,
    read_results,
    suite_fingerprint,
)
from offenc_bench.results.layout import CURVES_FILE, RESULT_FILE, current_run_dirs
from offenc_bench.safe_io import UnsafeInputError, check_name, inside

RUNS_DIR = "runs"
SUBMISSIONS_DIR = "submissions"
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class SubmissionError(ValueError):
    """A submission the leaderboard refuses; the message lists every reason, with the files."""


@dataclass
class Submission:
    """A checked submission: its runs, the leaderboard's, and where the accepted runs go."""

    name: str
    runs: list[RunResult]
    published: list[RunResult]
    target: Path


def _published(leaderboard: Path, skip: Path | None) -> list[RunResult]:
    """The leaderboard's runs and accepted submissions (without ``skip``, a submission being replaced)."""
    places = [leaderboard / RUNS_DIR]
    submissions = leaderboard / SUBMISSIONS_DIR
    if submissions.is_dir():
        places += [p for p in sorted(submissions.iterdir()) if p.is_dir() and p != skip]
    places = [p for p in places if p.is_dir() and any(p.rglob(RESULT_FILE))]
    return read_results(places) if places else []


def check_submission(results: Path, leaderboard: Path, name: str | None = None,
                     replace: bool = False) -> Submission:
    """Check ``results`` against the leaderboard in ``leaderboard``; raise :class:`SubmissionError`
    listing every problem (or :class:`~offenc_bench.report.load.ReportError` for a file it cannot trust)."""
    results, leaderboard = Path(results), Path(leaderboard)
    name = name or results.resolve().name
    if not NAME_PATTERN.match(name):
        raise SubmissionError(f"submission name {name!r}: use letters, digits, '.', '_' or '-' (at most 64), "
                              "for example --name my-lab-encoder")
    target = leaderboard / SUBMISSIONS_DIR / name
    if target.exists() and not replace:
        raise SubmissionError(f"{target} exists: a submission named {name!r} was accepted before; pass --replace "
                              "to replace it, or choose another --name")
    published = _published(leaderboard, skip=target)
    if not published:
        raise SubmissionError(f"{leaderboard}: no published runs under {RUNS_DIR}/ to check a submission against")
    try:
        runs = read_results(current_run_dirs(results))  # a rerun folder's manifest names the current runs
    except (ReportError, FileNotFoundError, UnsafeInputError) as err:
        raise SubmissionError(str(err)) from None
    problems: list[str] = []
    reference = suite_fingerprint(published[0].data)
    published_ids = {r.data["run_id"]: r.file for r in published}
    published_episodes = {episodes_digest(r.data): r.file for r in published}
    # a head's own algorithm options (the suite's `algorithm.head_options`) are part of the head's entry,
    # so they are not in the fingerprint; a submitted run of a published head must have the same ones
    head_options: dict[str, set[str]] = defaultdict(set)
    for run in published:
        head_options[run.data["head"]].add(_head_options_key(run.data))
    for run in runs:
        data, file = run.data, run.file
        if data["schema_version"] != 2:
            problems.append(f"{file}: schema version {data['schema_version']}; submissions need version 2 "
                            "(with CARLA route records): rerun with this offenc-bench")
            continue
        prov = data["provenance"]
        if not prov.get("versions", {}).get("offenc-bench") or not prov.get("suite_sha256"):
            problems.append(f"{file}: provenance lacks the offenc-bench version or the suite's SHA-256")
        diff = fingerprint_diff(reference, suite_fingerprint(data))
        if diff:
            problems.append(f"{file}: not the leaderboard's experiment (suite {published[0].data['suite']!r}): "
                            + ", ".join(diff))
        own = _head_options_key(data)
        if data["head"] in head_options and own not in head_options[data["head"]]:
            theirs = " or ".join(sorted(head_options[data["head"]]))
            problems.append(f"{file}: head {data['head']!r} trained with head_algorithm_options {own}, the "
                            f"leaderboard's runs of it with {theirs} (the suite's algorithm.head_options): "
                            "rerun with the board's suite")
        if data["run_id"] in published_ids:
            problems.append(f"{file}: run {data['run_id']} is already on the leaderboard "
                            f"({published_ids[data['run_id']]})")
        elif episodes_digest(data) in published_episodes:  # the same episodes under another run id
            problems.append(f"{file}: its episodes are those of {published_episodes[episodes_digest(data)]}, "
                            "already on the leaderboard; submit runs of your own")
    seeds = sorted({r.seed for r in published})
    entries: dict[tuple[str, str], set[int]] = defaultdict(set)
    for run in runs:
        entries[(run.data["encoder"], run.data["head"])].add(run.seed)
    for (encoder, head), have in sorted(entries.items()):
        missing = sorted(set(seeds) - have)
        if missing:
            problems.append(f"{encoder} x {head}: seeds {missing} missing (the leaderboard has seeds {seeds} "
                            "for every entry); run them all")
    if problems:
        lines = "\n".join(f"  - {p}" for p in problems)
        raise SubmissionError(f"submission {results} refused ({len(problems)} problem(s)):\n{lines}")
    return Submission(name, runs, published, target)


def episodes_digest(data: dict[str, Any]) -> str:
    """The content of a run, whatever it is called: the SHA-256 of its episodes (a resubmission of published
    runs under new ids has the same)."""
    return content_key(data.get("episodes"), 64)


def _head_options_key(data: dict[str, Any]) -> str:
    return json.dumps(data["config"].get("head_algorithm_options") or {}, sort_keys=True)


def merge_submission(submission: Submission, leaderboard: Path) -> Path:
    """Merge the accepted runs into ``submissions/<name>/`` and rebuild the leaderboard's report, staged: the
    board is copied beside itself (``.<board>.staging``), the runs are copied in and the report rebuilt
    there, and only then does the staged board take the board's place. Any failure before that leaves the
    board exactly as it was."""
    from offenc_bench.report.build import build_report

    board = Path(leaderboard)
    here = board.resolve()  # "." has no name to stage beside
    staging, old = here.with_name(f".{here.name}.staging"), here.with_name(f".{here.name}.replaced")
    for leftover in (staging, old):  # of a merge killed half-way
        shutil.rmtree(leftover, ignore_errors=True)
    try:
        shutil.copytree(board, staging, symlinks=True)
        target = staging / SUBMISSIONS_DIR / submission.name
        shutil.rmtree(target, ignore_errors=True)  # --replace: the earlier submission of this name goes
        for run in submission.runs:
            suite = check_name(run.data["suite"], "suite", str(run.file))
            destination = inside(target, target / suite / check_name(run.data["run_id"], "run_id", str(run.file)),
                                 str(run.file))
            destination.mkdir(parents=True)
            shutil.copy2(run.file, destination / RESULT_FILE)
            if run.file.with_name(CURVES_FILE).is_file():  # optional: result.json holds the episodes too
                shutil.copy2(run.file.with_name(CURVES_FILE), destination / CURVES_FILE)
        places = [staging / RUNS_DIR, staging / SUBMISSIONS_DIR]
        build_report([p for p in places if p.is_dir()], staging, shown_as=(staging, board))
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    here.rename(old)  # the swap: two renames in one folder, then the old board goes
    try:
        staging.rename(here)
    except BaseException:
        old.rename(here)
        raise
    shutil.rmtree(old, ignore_errors=True)
    return submission.target
