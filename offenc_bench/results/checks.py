"""The per-file checks of a ``result.json``: what a reader (the report, ``submit``, ``verify``) verifies in
each file before it trusts it, whoever wrote it. A result that lacks a required field, is of an unknown
schema version, fails the schema model or its content digest (schema 2,
:func:`offenc_bench.results.document.check_document`), or whose parts disagree (its episodes against the
``curves.csv`` beside it, its ``summary`` against the episodes recomputed, its rewards against the suite's
coefficients) is refused, each problem naming the field. :data:`CHECKS` is the list of per-file checks; a
new one is one more function appended to it.
"""

from __future__ import annotations

import csv
import math
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from offenc_bench.results.document import check_document
from offenc_bench.results.layout import CURVES_FILE
from offenc_bench.results.schema import READABLE_VERSIONS, SCHEMA_VERSION, Episode, ResultDocument, Scores
from offenc_bench.results.summary import METRICS, last_window_means, run_window

#: The ``result.json`` schema versions this report reads (those :mod:`offenc_bench.results.schema` reads).
SUPPORTED_SCHEMA_VERSIONS: frozenset[int] = frozenset(READABLE_VERSIONS)

#: The fields a version-1 result (the format before the schema model) must have: the oldest fields of
#: :class:`~offenc_bench.results.schema.ResultDocument`, whose JSON types are read from that one model.
SCHEMA_1_FIELDS = ("run_id", "suite", "encoder", "head", "seed", "routes", "config", "episodes", "summary")


def _json_type(annotation: Any) -> type:
    """The JSON type a field of the schema model holds: a model or a mapping is an object, a list a list."""
    origin = typing.get_origin(annotation) or annotation
    if isinstance(origin, type) and issubclass(origin, BaseModel):
        return dict
    return {dict: dict, list: list, str: str, int: int, float: float}[origin]


#: Top-level fields each schema version must have, with their JSON types, derived from the schema model
#: (version 2 files are also validated against ResultDocument as a whole).
REQUIRED_FIELDS: dict[int, dict[str, type | tuple[type, ...]]] = {
    1: {name: _json_type(ResultDocument.model_fields[name].annotation) for name in SCHEMA_1_FIELDS},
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
