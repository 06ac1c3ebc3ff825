"""Read result files for a report: find them, check each one, and check that they belong in one table.

A report refuses input it cannot trust, naming the file: a result that is not valid JSON, lacks a
required field, is of an unknown schema version, fails the schema model or its content digest (schema
2, :func:`offenc_bench.results.document.check_document`), or whose parts disagree (its episodes against the
``curves.csv`` beside it, its ``summary`` against the episodes recomputed): the per-file checks, owned by
the run record (:mod:`offenc_bench.results.checks`).

Runs that are each fine may still not belong in one table: runs of different suites (a different name
or a different env, routes, episode, algorithm or budget), of mixed schema versions, entries missing
seeds that others have, or one run twice. :func:`find_inconsistencies` says which runs differ and how;
a report refuses them unless told to mix (``--allow-mixed``).
"""

from __future__ import annotations

import hashlib
import json
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from offenc_bench.content_key import content_key
from offenc_bench.contracts import role_of
from offenc_bench.results.checks import check_result
from offenc_bench.results.layout import RESULT_FILE
from offenc_bench.safe_io import RESULT_LIMIT, UnsafeInputError, read_text

#: Config fields that are not part of "which experiment": the matrix axes and where it ran.
_ENTRY_FIELDS = ("encoder", "head", "seed")
_MACHINE_OPTIONS = ("device", "tensorboard")


class ReportError(ValueError):
    """Input a report refuses; the message names the file(s), the field and the fix."""


@dataclass
class RunResult:
    """One checked ``result.json`` and what the report groups it by."""

    file: Path
    data: dict[str, Any]
    suite_key: str = ""  # filled by :func:`label_runs`: the suite name, plus a hash if names collide
    encoder_label: str = ""
    head_label: str = ""

    @property
    def schema_version(self) -> int:
        return int(self.data["schema_version"])

    @property
    def seed(self) -> int:
        return int(self.data["seed"])

    @property
    def episodes(self) -> list[dict[str, Any]]:
        return self.data["episodes"]

    @property
    def records(self) -> list[dict[str, Any]]:
        return self.data.get("records") or []

    @property
    def probe(self) -> dict[str, Any] | None:
        return self.data.get("probe")

    @property
    def control(self) -> bool:
        """True for a control row of its suite (``controls:``, e.g. the ``state`` control): never ranked."""
        return self.data.get("control") is True

    @property
    def role(self) -> str:
        """What the row does on its board (:data:`~offenc_bench.contracts.ROLES`): as recorded, or for
        results written before runs recorded it, the default roles' (:func:`~offenc_bench.contracts.role_of`)."""
        return self.data.get("role") or role_of(str(self.data["encoder"]), self.control)


@dataclass(frozen=True)
class Issue:
    """Why some runs do not belong in one table: ``kind`` is schema, suite, seeds, duplicate or weights."""

    kind: str
    message: str


# --------------------------------------------------------------------------------------------- files


def find_result_files(paths: Iterable[Path]) -> list[Path]:
    """``result.json`` files from run directories, suite output directories or the files themselves."""
    found: list[Path] = []
    for path in paths:
        path = Path(path)
        if path.is_file():
            found.append(path)
        elif path.is_dir():
            files = sorted(path.rglob(RESULT_FILE))
            if not files:
                raise ReportError(
                    f"{path}: no {RESULT_FILE} under this directory; pass run directories, "
                    f"suite output directories or result files"
                )
            found.extend(files)
        else:
            raise ReportError(f"{path}: no such file or directory")
    unique = sorted({f.resolve(): f for f in found}.values(), key=lambda f: str(f))
    return unique


def read_result(file: Path) -> RunResult:
    """Read and check one result file; ``ReportError`` names the file and every problem found."""
    try:
        text = read_text(file, RESULT_LIMIT, "the result")
    except OSError as err:
        raise ReportError(f"{file}: cannot read ({err.strerror or err})") from None
    except UnsafeInputError as err:
        raise ReportError(str(err)) from None
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as err:
        why = err if isinstance(err, json.JSONDecodeError) else "nested too deeply"
        raise ReportError(
            f"{file}: not valid JSON ({why}): the file is truncated or was edited; "
            f"rerun the run or restore the file"
        ) from None
    problems = check_result(data, file)
    if problems:
        raise ReportError(f"{file}: rejected: " + "; ".join(problems))
    return RunResult(file=file, data=data)


def read_results(paths: Iterable[Path]) -> list[RunResult]:
    """Every result under ``paths``, checked (see :func:`read_result`)."""
    return [read_result(f) for f in find_result_files(paths)]


# ----------------------------------------------------------------------------------- grouping runs


def suite_fingerprint(data: dict[str, Any]) -> dict[str, Any]:
    """The config minus the matrix axes (encoder, head, seed) and where it ran (device): what makes two
    runs parts of one experiment."""
    # encoder_checkpoint and the like belong to the encoder entry, not to the experiment around it.
    config = {
        k: v
        for k, v in data["config"].items()
        if k not in _ENTRY_FIELDS and not k.startswith(("encoder_", "head_"))
    }
    algorithm = dict(config.get("algorithm") or {})
    if isinstance(algorithm.get("options"), dict):
        algorithm["options"] = {k: v for k, v in algorithm["options"].items() if k not in _MACHINE_OPTIONS}
    config["algorithm"] = algorithm
    return config


def fingerprint_hash(fingerprint: dict[str, Any]) -> str:
    return content_key(fingerprint, 8)


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for key, item in value.items():
            out.update(_flatten(item, f"{prefix}.{key}" if prefix else str(key)))
        return out
    return {prefix: value}


def fingerprint_diff(a: dict[str, Any], b: dict[str, Any], limit: int = 6) -> list[str]:
    """``field: A vs B`` for each dotted field where two fingerprints differ."""
    flat_a, flat_b = _flatten(a), _flatten(b)
    keys = sorted(set(flat_a) | set(flat_b), key=lambda k: (k != "suite", k))
    diffs = [
        f"{k}: {json.dumps(flat_a.get(k, '<absent>'))} vs {json.dumps(flat_b.get(k, '<absent>'))}"
        for k in keys
        if flat_a.get(k, "<absent>") != flat_b.get(k, "<absent>")
    ]
    return diffs[:limit] + ([f"and {len(diffs) - limit} more fields"] if len(diffs) > limit else [])


def _files(runs: Sequence[RunResult], limit: int = 4) -> str:
    names = [str(r.file) for r in runs[:limit]]
    more = f" and {len(runs) - limit} more" if len(runs) > limit else ""
    return ", ".join(names) + more


def _options_label(name: str, options: dict[str, Any]) -> str:
    inner = ",".join(
        f"{k}={json.dumps(v) if not isinstance(v, str) else v}" for k, v in sorted(options.items())
    )
    return f"{name}[{inner}]" if inner else name


def label_runs(runs: Sequence[RunResult]) -> None:
    """Set each run's suite key and encoder/head labels.

    A suite name whose runs have more than one fingerprint gets ``#<hash>``; an encoder (or head) name
    with more than one set of options in a suite gets its options in brackets, so rows never merge
    different experiments.
    """
    prints: dict[str, set[str]] = defaultdict(set)
    for run in runs:
        prints[run.data["suite"]].add(fingerprint_hash(suite_fingerprint(run.data)))
    for run in runs:
        name = run.data["suite"]
        run.suite_key = (
            name if len(prints[name]) == 1 else f"{name}#{fingerprint_hash(suite_fingerprint(run.data))}"
        )
    for part in ("encoder", "head"):
        variants: dict[tuple[str, str], dict[str, str]] = defaultdict(dict)
        for run in runs:
            identity = _variant(run.data["config"], part)
            variants[(run.suite_key, run.data[part])][identity] = _options_label(
                run.data[part], (run.data["config"].get(part) or {}).get("options") or {}
            )
        for run in runs:
            name, found = run.data[part], variants[(run.suite_key, run.data[part])]
            identity = _variant(run.data["config"], part)
            label = name
            if len(found) > 1:
                label = found[identity]
                if list(found.values()).count(label) > 1:  # same options, other checkpoint or pretraining
                    label += "@" + hashlib.sha256(identity.encode()).hexdigest()[:6]
            setattr(run, f"{part}_label", label)


def _variant(config: dict[str, Any], part: str) -> str:
    """What makes an encoder (head) entry itself: its spec without the name, and its checkpoint."""
    spec = {k: v for k, v in (config.get(part) or {}).items() if k != "name"}
    extra = {k: v for k, v in config.items() if k.startswith(f"{part}_")}
    return json.dumps({"spec": spec, **extra}, sort_keys=True)


def find_inconsistencies(runs: Sequence[RunResult]) -> list[Issue]:
    """What keeps ``runs`` out of one table: mixed schema versions, different suites, missing seeds,
    duplicate runs. Call after :func:`label_runs`."""
    issues: list[Issue] = []
    by_version: dict[int, list[RunResult]] = defaultdict(list)
    for run in runs:
        by_version[run.schema_version].append(run)
    if len(by_version) > 1:
        parts = "; ".join(
            f"version {v} ({len(rs)} runs): {_files(rs)}" for v, rs in sorted(by_version.items())
        )
        issues.append(Issue("schema", f"runs of different result schema versions: {parts}"))

    by_suite: dict[str, list[RunResult]] = defaultdict(list)
    for run in runs:
        by_suite[run.suite_key].append(run)
    if len(by_suite) > 1:
        keys = sorted(by_suite)
        first = suite_fingerprint(by_suite[keys[0]][0].data)
        groups = "; ".join(f"suite {k!r} ({len(by_suite[k])} runs): {_files(by_suite[k])}" for k in keys)
        diffs = [
            f"{keys[0]!r} vs {k!r}: "
            + ", ".join(fingerprint_diff(first, suite_fingerprint(by_suite[k][0].data)))
            for k in keys[1:]
        ]
        issues.append(
            Issue(
                "suite", f"runs of {len(keys)} different suites: {groups}. They differ in " + "; ".join(diffs)
            )
        )

    for key, suite_runs in sorted(by_suite.items()):
        entries: dict[tuple[str, str], list[RunResult]] = defaultdict(list)
        for run in suite_runs:
            entries[(run.encoder_label, run.head_label)].append(run)
        by_seed: dict[tuple[str, str, int], list[RunResult]] = defaultdict(list)
        for run in suite_runs:
            by_seed[(run.encoder_label, run.head_label, run.seed)].append(run)
        for (encoder, head, seed), same in sorted(by_seed.items()):
            if len(same) > 1:
                issues.append(
                    Issue(
                        "duplicate",
                        f"suite {key!r}: {encoder}/{head} seed {seed} appears "
                        f"{len(same)} times: {_files(same)} (keep one)",
                    )
                )
        seeds = sorted({run.seed for run in suite_runs})
        matrix = [r for r in suite_runs if not r.control]  # controls are rows of their own, not matrix cells
        encoders = sorted({r.encoder_label for r in matrix})
        heads = sorted({r.head_label for r in matrix})
        excluded = _excluded_cells(matrix)
        cells = [(e, h) for e in encoders for h in heads if (e, h) not in excluded]
        cells += sorted({(r.encoder_label, r.head_label) for r in suite_runs if r.control})
        for encoder, head in cells:
            if True:
                have = sorted({r.seed for r in entries.get((encoder, head), [])})
                missing = [s for s in seeds if s not in have]
                if not missing:
                    continue
                if not have:
                    issues.append(
                        Issue(
                            "seeds",
                            f"suite {key!r}: entry {encoder}/{head} has no runs at all "
                            f"(other entries have seeds {_seeds(seeds)})",
                        )
                    )
                else:
                    runs_text = _files(entries[(encoder, head)])
                    issues.append(
                        Issue(
                            "seeds",
                            f"suite {key!r}: entry {encoder}/{head} lacks seeds "
                            f"{_seeds(missing)} (has {_seeds(have)}, other entries have "
                            f"{_seeds(seeds)}; its runs: {runs_text})",
                        )
                    )
        issues += _mixed_weights(key, suite_runs)
    return issues


def _mixed_weights(suite: str, runs: Sequence[RunResult]) -> list[Issue]:
    """One issue per encoder whose runs loaded different weights (``provenance.encoder_checkpoint_sha256``).

    A checkpoint's id hashes its recipe and its corpus' fingerprint, not the videos' bytes, so pretraining
    again on a re-rendered corpus can give other weights under the same id; rows of one encoder (seeds of
    an entry, or its heads, which the head comparison sets side by side) must share one set of weights.
    """
    by_encoder: dict[str, dict[str, list[RunResult]]] = defaultdict(lambda: defaultdict(list))
    for run in runs:
        digest = (run.data.get("provenance") or {}).get("encoder_checkpoint_sha256")
        if digest:
            by_encoder[run.encoder_label][digest].append(run)
    issues = []
    for encoder, weights in sorted(by_encoder.items()):
        if len(weights) < 2:
            continue
        parts = "; ".join(
            f"sha256 {digest[:12]}: " + ", ".join(
                f"{head} seeds {_seeds(sorted(r.seed for r in same if r.head_label == head))}"
                for head in sorted({r.head_label for r in same})
            )
            for digest, same in sorted(weights.items(), key=lambda item: min(r.seed for r in item[1]))
        )
        issues.append(Issue(
            "weights",
            f"suite {suite!r}: encoder {encoder} ran on {len(weights)} different weights ({parts}); "
            "rerun its runs on one checkpoint file",
        ))
    return issues


def _excluded_cells(runs: Sequence[RunResult]) -> set[tuple[str, str]]:
    """The (encoder label, head label) cells the suite's ``exclude`` rules leave out (recorded in each
    result's ``exclude``), so the completeness check does not count them as missing."""
    from offenc_bench.suite.schema import ExcludeRule

    rules = {json.dumps(rule, sort_keys=True) for r in runs for rule in r.data.get("exclude") or []}
    if not rules:
        return set()
    parsed = [ExcludeRule.model_validate(json.loads(rule)) for rule in rules]
    encoders = {r.encoder_label: str(r.data["encoder"]) for r in runs}
    heads = {r.head_label: str(r.data["head"]) for r in runs}
    return {(e, h) for e, en in encoders.items() for h, hn in heads.items()
            if any(rule.matches(en, hn) for rule in parsed)}


def _seeds(seeds: Iterable[int]) -> str:
    return ", ".join(str(s) for s in seeds)


@dataclass
class LoadedRuns:
    """The checked runs of a report and what was accepted about them under ``--allow-mixed``."""

    runs: list[RunResult]
    issues: list[Issue] = field(default_factory=list)


def load_runs(paths: Iterable[Path], allow_mixed: bool = False) -> LoadedRuns:
    """Read, check and label every result under ``paths``; refuse inconsistent runs unless ``allow_mixed``.

    With ``allow_mixed`` duplicate runs keep the first file (sorted by path) and every issue is returned,
    so the report's metadata can list what it mixed. Folders written by ``run --shard I/N`` are merged
    through their shard files: only the runs they list, and gaps or overlaps among the shards are issues
    (:func:`offenc_bench.results.shards.check_shards`).
    """
    from offenc_bench.results.shards import check_shards, shard_run_dirs

    paths = list(paths)
    shard_dirs = shard_run_dirs(paths)  # shard folders: the runs their shard files list
    shard_issues = [Issue(f"shard {p.kind}", p.message) for p in check_shards(paths)] if shard_dirs is not None else []
    runs = read_results(shard_dirs if shard_dirs else paths)
    if not runs:
        raise ReportError("no result files given")
    label_runs(runs)
    issues = shard_issues + find_inconsistencies(runs)
    if issues and not allow_mixed:
        lines = "\n".join(f"  - {issue.message}" for issue in issues)
        raise ReportError(
            f"these runs do not belong in one table:\n{lines}\n"
            f"Report them separately, or pass --allow-mixed to put them in one table anyway "
            f"(the issues are then written into the report's metadata)."
        )
    kept: dict[tuple[str, str, str, int], RunResult] = {}
    for run in runs:
        kept.setdefault((run.suite_key, run.encoder_label, run.head_label, run.seed), run)
    return LoadedRuns(runs=list(kept.values()), issues=issues)
