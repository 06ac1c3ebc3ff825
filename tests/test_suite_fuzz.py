"""Bad suites, fuzzed: every malformed suite ends in exit 2 with one message naming the file and the field.

Hypothesis breaks one thing in a small valid suite: an unknown key anywhere (plugin options included), a
value of the wrong type, a value out of its range, a YAML syntax error, or a file or route that does not
exist. `offenc-bench validate` (the same loading and checks `run` does before any work) must answer each
with exit 2 and an ``error:`` message that names the suite file and what broke, never with a traceback.
"""

from __future__ import annotations

import contextlib
import copy
import io
import math
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from offenc_bench.cli import main

#: A valid tiny suite (checked by the first test); every fuzz case breaks exactly one thing in it.
BASE: dict[str, Any] = {
    "suite": "fuzz",
    "description": "a valid suite that each case breaks once",
    "routes": {"file": "routes_training.xml", "ids": ["31"]},
    "env": {"name": "highway", "options": {"image_size": 32}},
    "episode": {"max_steps": 10, "reward": {"lane_invasion": -2.0, "collision": -30.0}},
    "encoders": [{"name": "random", "options": {"width": 8}}],
    "heads": ["avg1d_s"],
    "controls": [{"encoder": "state", "head": "fc_s"}],
    "algorithm": {"name": "ppo", "options": {"num_steps_per_env": 8, "learning_rate": 0.0003, "gamma": 0.9}},
    "seeds": [0, 1],
    "num_envs": 2,
    "budget": {"episodes": 1},
    "evaluation": {"episodes_per_route": 1, "max_steps": 20, "start": "route_start"},
    "resources": {"cpus": 1.0, "gpus": 0.0, "env_workers": 0},
    "compute_budget": {"hours": 1.0, "cpus": 2},
}

Path_ = tuple[str | int, ...]


def _nodes(value: Any, path: Path_ = ()) -> list[tuple[Path_, Any]]:
    """Every (path, value) in the suite, containers and leaves alike."""
    found = [(path, value)]
    if isinstance(value, dict):
        for key, item in value.items():
            found += _nodes(item, (*path, key))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            found += _nodes(item, (*path, i))
    return found


DICTS = [p for p, v in _nodes(BASE) if isinstance(v, dict)]
#: leaves whose type a wrong one replaces (route ids are strings, and any string is a valid id type, so
#: they are broken by the missing-route case instead; the description is free text)
LEAVES = [(p, v) for p, v in _nodes(BASE) if p and not isinstance(v, (dict, list))
          and p[:2] != ("routes", "ids") and p != ("description",)]

#: values out of range for a field (each strategy gives only invalid values)
NEGATIVE_OR_ZERO = st.integers(max_value=0)
OUT_OF_RANGE: dict[Path_, st.SearchStrategy] = {
    ("episode", "max_steps"): NEGATIVE_OR_ZERO,
    ("num_envs",): NEGATIVE_OR_ZERO | st.integers(min_value=257),
    ("budget", "episodes"): NEGATIVE_OR_ZERO,
    ("evaluation", "episodes_per_route"): NEGATIVE_OR_ZERO | st.integers(min_value=101),
    ("evaluation", "max_steps"): NEGATIVE_OR_ZERO,
    ("resources", "cpus"): st.floats(max_value=0) | st.floats(min_value=1025, allow_infinity=False) | st.just(math.nan),
    ("resources", "gpus"): st.floats(max_value=-1e-6) | st.floats(min_value=64.5, allow_infinity=False),
    ("resources", "env_workers"): st.integers(max_value=-1) | st.integers(min_value=257),
    ("compute_budget", "hours"): st.floats(max_value=0),
    ("compute_budget", "cpus"): NEGATIVE_OR_ZERO,
    ("env", "options", "image_size"): st.integers(max_value=15) | st.integers(min_value=513),
    ("encoders", 0, "options", "width"): NEGATIVE_OR_ZERO,
    ("algorithm", "options", "num_steps_per_env"): NEGATIVE_OR_ZERO,
    ("algorithm", "options", "learning_rate"): st.floats(max_value=0) | st.sampled_from([math.inf, math.nan]),
    ("algorithm", "options", "gamma"): st.floats(min_value=1.001, allow_infinity=False) | st.floats(max_value=-0.001),
    ("evaluation", "start"): st.text("abcdefxyz_", min_size=1).filter(lambda s: s not in ("random",)),
    ("seeds",): st.just([0, 0]),
}

#: a key no field or option of any plugin has
UNKNOWN_KEYS = st.text("abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=12).map(lambda s: f"zz{s}")


@dataclass
class Case:
    kind: str
    text: str
    field: str | None  # a word the message must hold (the field, key or file that broke); None: any


def _set(suite: dict[str, Any], path: Path_, value: Any) -> dict[str, Any]:
    suite = copy.deepcopy(suite)
    target: Any = suite
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return suite


def _dump(suite: dict[str, Any]) -> str:
    return yaml.safe_dump(suite, sort_keys=False)


def _word(path: Path_) -> str:
    """The last named key of a path (``("encoders", 0, "options", "width")`` -> ``width``)."""
    return next(str(k) for k in reversed(path) if isinstance(k, str))


@st.composite
def unknown_key(draw) -> Case:
    path = draw(st.sampled_from(DICTS))
    key = draw(UNKNOWN_KEYS)
    value = draw(st.integers() | st.text(max_size=5) | st.booleans())
    return Case("unknown key", _dump(_set(BASE, (*path, key), value)), key)


def _wrong_for(value: Any) -> st.SearchStrategy:
    """Values that are not of ``value``'s type, in a form no lax parser turns back into one."""
    containers = st.sampled_from([[1, 2], {"zz": 1}])
    if isinstance(value, bool):
        return containers | st.text("xyzq", min_size=2)
    if isinstance(value, (int, float)):
        return containers | st.text("xyzq", min_size=1)
    return containers  # strings: any scalar is a string to YAML-typed fields, a container is not


@st.composite
def wrong_type(draw) -> Case:
    path, value = draw(st.sampled_from(LEAVES))
    return Case("wrong type", _dump(_set(BASE, path, draw(_wrong_for(value)))), None if path[0] == "heads"
                or path[0] == "controls" else _word(path))


@st.composite
def out_of_range(draw) -> Case:
    path = draw(st.sampled_from(sorted(OUT_OF_RANGE, key=str)))
    value = draw(OUT_OF_RANGE[path])
    return Case("out of range", _dump(_set(BASE, path, value)), _word(path))


BREAKS = [
    "key: [unclosed",
    "\tindented: with a tab",
    "bad: 'unterminated quote",
    "- a list item among keys",
    "{a: 1",
    ": no key",
    "num_envs: 2\nnum_envs: 3",  # a duplicate key
    "&anchor x: *missing",
]


@st.composite
def broken_yaml(draw) -> Case:
    lines = _dump(BASE).splitlines()
    at = draw(st.integers(min_value=0, max_value=len(lines)))
    broken = [*lines[:at], draw(st.sampled_from(BREAKS)), *lines[at:]]
    return Case("broken yaml", "\n".join(broken) + "\n", None)


@st.composite
def missing_file(draw) -> Case:
    name = draw(st.text("abcdefghij", min_size=1, max_size=8))
    choice = draw(st.sampled_from(["routes", "route id", "checkpoint", "probe", "pretrain"]))
    if choice == "routes":
        return Case("missing file", _dump(_set(BASE, ("routes", "file"), f"missing_{name}.xml")), f"missing_{name}")
    if choice == "route id":
        return Case("missing file", _dump(_set(BASE, ("routes", "ids"), [f"9{len(name)}{name}"])), "ids")
    if choice == "checkpoint":
        encoder = {"name": "moco", "options": {"width": 8}, "checkpoint": f"missing_{name}.pt"}
        return Case("missing file", _dump(_set(BASE, ("encoders", 0), encoder)), f"missing_{name}")
    if choice == "probe":
        return Case("missing file", _dump({**BASE, "probe": {"data": f"missing_{name}"}}), "probe")
    encoder = {"name": "moco", "options": {"width": 8}, "pretrain": {"data": f"missing_{name}", "steps": 2}}
    return Case("missing file", _dump(_set(BASE, ("encoders", 0), encoder)), f"missing_{name}")


MALFORMED = st.one_of(unknown_key(), wrong_type(), out_of_range(), broken_yaml(), missing_file())


def _validate(path: Path) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["validate", str(path)])
    return code, err.getvalue()


def test_the_base_suite_is_valid(tmp_path):
    path = tmp_path / "suite.yaml"
    path.write_text(_dump(BASE))
    assert _validate(path) == (0, "")


def test_a_thousand_malformed_suites_each_end_in_exit_2_naming_file_and_field(tmp_path):
    path = tmp_path / "suite.yaml"
    kinds: dict[str, int] = {}

    @settings(max_examples=1100, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
    @given(MALFORMED)
    def check(case: Case) -> None:
        path.write_text(case.text)
        code, err = _validate(path)
        assert code == 2, f"{case.kind}: exit {code}, stderr {err!r}\n{case.text}"
        assert "Traceback" not in err, f"{case.kind}: a traceback\n{err}"
        # one line, or (schema errors) "error: invalid suite:" and one "<file>:<line>: <field>: ..." line each
        assert err.startswith("error: "), f"{case.kind}: not our error line: {err!r}"
        assert f"{path}:" in err, f"{case.kind}: the message does not name the file: {err!r}"
        if case.field is not None:
            assert case.field in err, f"{case.kind}: the message does not name {case.field!r}: {err!r}"
        kinds[case.kind] = kinds.get(case.kind, 0) + 1

    check()
    assert sum(kinds.values()) >= 1000, kinds
    assert set(kinds) == {"unknown key", "wrong type", "out of range", "broken yaml", "missing file"}, kinds


def test_a_malformed_suite_exits_2_from_the_real_command_line(tmp_path):
    path = tmp_path / "suite.yaml"
    path.write_text(_dump(_set(BASE, ("num_envs",), "many")))
    done = subprocess.run([sys.executable, "-m", "offenc_bench", "validate", str(path)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stderr.startswith("error: ") and f"{path}:" in done.stderr and "num_envs" in done.stderr
