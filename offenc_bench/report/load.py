"""Read result files for a report: find them, check each one, and check that they belong in one table.

A report refuses input it cannot trust, naming the file: a result that is not valid JSON, lacks a
required field, is of an unknown schema version, fails the schema model or its content digest (schema
2, :func:`offenc_bench.results.document.check_document`), or whose parts disagree (its episodes against the
``curves.csv`` beside it, its ``summary`` against the episodes recomputed). :data:`CHECKS` is the list
of per-file checks; a new one (a content digest, say) is one more function appended to it.

Runs that are each fine may still not belong in one table: runs of different suites (a different name
or a different env, routes, episode, algorithm or budget), of mixed schema versions, entries missing
seeds that others have, or one run twice. :func:`find_inconsistencies` says which runs differ and how;
a report refuses them unless told to mix (``--allow-mixed``).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from offenc_bench.content_key import content_key
from offenc_bench.contracts import role_of
from offenc_bench.report.stats import METRICS, last_window_means, run_window
from offenc_bench.results.document import check_document
from offenc_bench.results.layout import CURVES_FILE, RESULT_FILE
from offenc_bench.results.schema import READABLE_VERSIONS, SCHEMA_VERSION, Episode, Scores
from offenc_bench.safe_io import RESULT_LIMIT, UnsafeInputError, read_text

#: The ``result.json`` schema versions this report reads (those :mod:`offenc_bench.results.schema` reads).
SUPPORTED_SCHEMA_VERSIONS: frozenset[int] = frozenset(READABLE_VERSIONS)

#: Top-level fields each schema version must have, with their JSON types (version 1 has no model: it is
#: the format before result_schema; version 2 files are also validated against ResultDocument).
REQUIRED_FIELDS: dict[int, dict[str, type | tuple[type, ...]]] = {
    1: {
        "run_id": str,
        "suite": str,
        "encoder": str,
        "head": str,
        "seed": int,
        "routes": dict,
        "config": dict,
        "episodes": list,
        "summary": dict,
    },
}
REQUIRED_FIELDS[2] = {**REQUIRED_FIELDS[1], "records": list}
#: Fields that only version 2 writes: a version-1 file holding one is a version-2 file whose version was set
#: back, which would skip its digest check (an edited file passing as an old, unverifiable one).
V2_ONLY_FIELDS = ("digest", "records", "evaluation", "head_tap", "control", "role", "exclude")

#: The JSON types a schema field of each Python type may hold (a float field may be written as 3).
_JSON_TYPES: dict[Any, type | tuple[type, ...]] = {int: int, str: str, float: (int, float)}
#: Each episode's fields and JSON types, from the schema model (:class:`~offenc_bench.results.schema.Episode`).
EPISODE_FIELDS: dict[str, type | tuple[type, ...]] = {
    name: _JSON_TYPES[info.annotation] for name, info in Episode.model_fields.items()
}
SCORE_FIELDS = tuple(Scores.model_fields)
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


# -------------------------------------------------------------------------------------------- checks

Check = Callable[[dict[str, Any], Path], list[str]]


def _type_name(kind: type | tuple[type, ...]) -> str:
    names = {int: "integer", float: "number", str: "string", dict: "object", list: "list"}
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return " or ".join(names.get(k, k.__name__) for k in kinds)


def _is(value: Any, kind: type | tuple[type, ...]) -> bool:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if isinstance(value, bool):  # JSON true is not a number here
        return bool in kinds
    return isinstance(value, kinds) or (float in kinds and isinstance(value, int))


def check_schema(data: Any, file: Path) -> list[str]:
    """A JSON object of a supported ``schema_version`` with the fields that version requires."""
    if not isinstance(data, dict):
        return [f"not an offenc-bench result (a JSON {type(data).__name__}, expected an object)"]
    version = data.get("schema_version")
    if version not in SUPPORTED_SCHEMA_VERSIONS or isinstance(version, bool):
        supported = ", ".join(str(v) for v in sorted(SUPPORTED_SCHEMA_VERSIONS))
        return [
            f"schema_version {version!r} is not supported (this offenc-bench reads {supported}); "
            f"upgrade offenc-bench or rerun the run"
        ]
    problems = []
    if version == 1:
        later = [name for name in V2_ONLY_FIELDS if name in data]
        if later:
            return [f"schema_version is 1, but the file holds version-2 fields ({', '.join(later)}): a version-2 "
                    "result whose version was set back, which would skip its digest check; rerun the run, or "
                    "restore the file as it was written"]
    for name, kind in REQUIRED_FIELDS[version].items():
        if name not in data:
            problems.append(f"missing field {name!r} (schema version {version} requires it)")
        elif not _is(data[name], kind):
            problems.append(f"field {name!r} is {type(data[name]).__name__}, expected {_type_name(kind)}")
    return problems


def check_written_schema(data: dict[str, Any], file: Path) -> list[str]:
    """A result of the version this code writes: the full schema model and its content digest."""
    if data["schema_version"] != SCHEMA_VERSION:
        return []  # older versions carry no digest; the checks below are all they get
    try:
        check_document(data, file)
    except ValueError as err:
        return [str(err).removeprefix(f"{file}: ")]
    return []


def check_identity(data: dict[str, Any], file: Path) -> list[str]:
    """The top-level suite, encoder, head and seed agree with the resolved ``config``."""
    config = data["config"]
    expected = {
        "suite": config.get("suite"),
        "encoder": (config.get("encoder") or {}).get("name"),
        "head": (config.get("head") or {}).get("name"),
        "seed": config.get("seed"),
    }
    return [
        f"field {name!r} is {data[name]!r} but config says {value!r}"
        for name, value in expected.items()
        if data[name] != value
    ]


def check_episodes(data: dict[str, Any], file: Path) -> list[str]:
    """Every episode has its fields, numbered 0, 1, 2, ... in order."""
    problems = []
    for index, episode in enumerate(data["episodes"]):
        if not isinstance(episode, dict):
            return [f"episodes[{index}] is not an object"]
        for name, kind in EPISODE_FIELDS.items():
            if name not in episode:
                problems.append(f"episodes[{index}] has no {name!r}")
            elif not _is(episode[name], kind) or (kind is not str and not _finite(episode[name])):
                problems.append(
                    f"episodes[{index}].{name} is {episode[name]!r}, expected a finite {_type_name(kind)}"
                )
        if problems:
            return problems[:3]
        if episode["episode"] != index:
            return [
                f"episodes[{index}].episode is {episode['episode']} (episodes must be numbered 0, 1, 2, "
                f"... in order): the list was cut or reordered"
            ]
    return []


def _finite(value: Any) -> bool:
    """A finite number (an integer too large for a float, such as 10**400, is not)."""
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


def check_consistency(data: dict[str, Any], file: Path) -> list[str]:
    """The fields agree with each other as a run writes them: each episode's reward is the suite's reward
    coefficients times its lane invasions and collisions, its steps between 1 and the episode limit, its
    route one of the run's routes, and ``env_steps`` the finished episodes' steps plus at most one
    unfinished episode per env."""
    config = data["config"]
    try:
        coefficients = config["episode"]["reward"]
        limit, envs = int(config["episode"]["max_steps"]), int(config["num_envs"])
        routes = {str(r) for r in data["routes"]["ids"]}
        per_invasion, per_collision = float(coefficients["lane_invasion"]), float(coefficients["collision"])
    except (KeyError, TypeError, ValueError, OverflowError):
        return ["config lacks episode.reward, episode.max_steps or num_envs, or routes lacks ids"]
    for index, e in enumerate(data["episodes"]):
        where = f"episodes[{index}]"
        expected = per_invasion * e["lane_invasions"] + per_collision * e["collisions"]
        if abs(float(e["reward"]) - expected) > 1e-6 * max(1.0, abs(expected)):
            return [f"{where}.reward is {e['reward']}, but {per_invasion:g} x {e['lane_invasions']} lane invasions "
                    f"{per_collision:+g} x {e['collisions']} collisions is {expected:g} (config.episode.reward)"]
        if not 1 <= e["steps"] <= limit:
            return [f"{where}.steps is {e['steps']}, outside 1..{limit} (config.episode.max_steps)"]
        if not 0 <= e["lane_invasions"] <= e["steps"] or e["collisions"] not in (0, 1):
            return [f"{where}: {e['lane_invasions']} lane invasions and {e['collisions']} collisions in "
                    f"{e['steps']} steps (at most one invasion a step, one collision an episode)"]
        if str(e["route_id"]) not in routes:
            return [f"{where}.route_id {e['route_id']!r} is not one of the run's routes ({', '.join(sorted(routes))})"]
    finished = sum(int(e["steps"]) for e in data["episodes"])
    if "env_steps" in data and not finished <= data["env_steps"] <= finished + envs * limit:
        return [f"env_steps is {data['env_steps']}, but the episodes hold {finished} steps and {envs} envs can "
                f"leave at most {envs * limit} more unfinished"]
    return []


def check_summary(data: dict[str, Any], file: Path) -> list[str]:
    """``summary`` equals the last-window means recomputed from ``episodes``."""
    episodes = data["episodes"]
    expected = last_window_means(episodes, run_window(len(episodes)))
    summary = data["summary"]
    problems = []
    for name in (*METRICS, "episodes"):
        got = summary.get(name)
        want = expected[name]
        if not _is(got, (int, float)):
            problems.append(f"summary.{name} is {got!r}, expected a number")
        elif not (
            math.isclose(float(got), want, rel_tol=1e-9, abs_tol=1e-9)
            or (math.isnan(want) and math.isnan(float(got)))
        ):
            problems.append(
                f"summary.{name} is {got} but the episodes give {want:.6g}: "
                f"the episodes or the summary were changed"
            )
    return problems


def check_curves(data: dict[str, Any], file: Path) -> list[str]:
    """The ``curves.csv`` beside the file, if there is one, holds the same episodes."""
    curves = file.parent / CURVES_FILE
    if not curves.is_file():
        return []  # a result copied alone is fine: the episodes are in result.json
    try:
        with curves.open(encoding="utf-8", newline="") as handle:
            rows = list(csv.DictReader(handle))
    except (OSError, csv.Error, UnicodeDecodeError) as err:
        return [f"{curves} is unreadable ({err})"]
    episodes = data["episodes"]
    if len(rows) != len(episodes):
        return [
            f"{curves} has {len(rows)} episodes but episodes has {len(episodes)}: one of them is "
            f"truncated or belongs to another run"
        ]
    for index, (row, episode) in enumerate(zip(rows, episodes, strict=True)):
        for name in EPISODE_FIELDS:
            value = row.get(name)
            same = (
                value == episode[name]
                if name == "route_id"
                else (value is not None and _float(value) == float(episode[name]))
            )
            if not same:
                return [
                    f"{curves} row {index + 2} {name}={value!r} differs from episodes[{index}].{name}="
                    f"{episode[name]!r}"
                ]
    return []


def _float(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def check_records(data: dict[str, Any], file: Path) -> list[str]:
    """Schema 2 evaluation records: CARLA leaderboard 1.0 fields, scores in range and consistent."""
    problems = []
    for index, record in enumerate(data.get("records") or []):
        where = f"records[{index}]"
        if not isinstance(record, dict):
            return [f"{where} is not an object"]
        if not isinstance(record.get("route_id"), str):
            problems.append(f"{where}.route_id is {record.get('route_id')!r}, expected a string")
        if not isinstance(record.get("status"), str):
            problems.append(f"{where}.status is {record.get('status')!r}, expected a string")
        if not isinstance(record.get("infractions", {}), dict):
            problems.append(f"{where}.infractions is not an object")
        scores = record.get("scores")
        if not isinstance(scores, dict):
            problems.append(
                f"{where}.scores is {scores!r}, expected an object with {', '.join(SCORE_FIELDS)}"
            )
            continue
        bad = [
            n for n in SCORE_FIELDS if not _is(scores.get(n), (int, float)) or not math.isfinite(scores[n])
        ]
        if bad:
            problems.append(f"{where}.scores lacks finite {', '.join(bad)}")
            continue
        ranges = {"score_route": 100.0, "score_penalty": 1.0, "score_composed": 100.0}
        for name, top in ranges.items():
            if not 0.0 <= scores[name] <= top + 1e-9:
                problems.append(f"{where}.scores.{name} is {scores[name]}, outside 0..{top:g}")
        # CARLA: composed = route completion x infraction penalty (0.05: room for rounded fields).
        if abs(scores["score_route"] * scores["score_penalty"] - scores["score_composed"]) > 0.05:
            problems.append(
                f"{where}.scores.score_composed is {scores['score_composed']} but score_route x "
                f"score_penalty is {scores['score_route'] * scores['score_penalty']:.4g}"
            )
        if len(problems) >= 3:
            break
    return problems


def check_probe(data: dict[str, Any], file: Path) -> list[str]:
    """A ``probe`` entry, when present, has R^2 numbers per tap and target."""
    probe = data.get("probe")
    if probe is None:
        return []
    r2 = probe.get("r2") if isinstance(probe, dict) else None
    if not isinstance(r2, dict) or not r2:
        return ["probe has no 'r2' object of per-tap R^2 values"]
    for tap, targets in r2.items():
        if not isinstance(targets, dict) or not all(_is(v, (int, float)) for v in targets.values()):
            return [f"probe.r2.{tap} is not an object of numbers"]
    return []


#: The per-file checks, in order; each returns the problems it found (empty: fine). The first must be
#: :func:`check_schema`: later checks rely on the fields it guarantees.
CHECKS: list[Check] = [
    check_schema,
    check_written_schema,
    check_identity,
    check_episodes,
    check_consistency,
    check_summary,
    check_curves,
    check_records,
    check_probe,
]


def check_result(data: Any, file: Path) -> list[str]:
    """Run :data:`CHECKS` on one parsed result; stops at the first check that finds something."""
    for check in CHECKS:
        problems = check(data, file)
        if problems:
            return problems
    return []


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
