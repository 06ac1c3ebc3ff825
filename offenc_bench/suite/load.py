"""Suites: the YAML that says what to score, validated with precise errors and expanded into runs.

A suite mimics a CARLA leaderboard: routes, an env, episode rules and reward, and the matrix of
encoders x heads x seeds trained by one algorithm under one budget::

    suite: quick
    description: CPU smoke test of the study
    routes: {file: routes_training.xml, ids: ["31", "35", "46"]}
    env: {name: highway, options: {image_size: 64}}
    episode: {max_steps: 400, reward: {lane_invasion: -2.0, collision: -30.0}}
    encoders:
      - random
      - {name: e2e, options: {width: 16}}
      - {name: moco, options: {width: 16}, checkpoint: checkpoints/moco.pt}
      - {name: byol, options: {width: 16}, pretrain: {data: videos/, steps: 2000, lr: 1.0e-3}}
    heads: [avg1d_s, pro1d_s]
    exclude: [{encoder: dpc, head: "pro1d_*"}]   # cells not to run (dpc has no proj tap)
    controls: [{encoder: state, head: fc_s}]    # control rows: run for every seed, marked, never ranked
    algorithm: {name: ppo, options: {learning_rate: 3.0e-4}}
    # algorithm: {..., head_options: [{heads: "pro1d_*", options: {learning_rate: 1.0e-4}}]}  # some heads
    seeds: [0, 1, 2]
    num_envs: 10
    budget: {episodes: 200}

An encoder entry may name a ``checkpoint`` written by ``offenc-bench pretrain`` (a path relative to the
suite file), or give a ``pretrain`` block: ``data`` (a video folder, relative to the suite file) plus any
loop option (``offenc_bench.pretrain.config.LOOP_FIELDS``: steps, batch_size, lr, ...) and scheme option
(temperature, queue_size, beta, ...). ``image_size`` defaults to the env's ``image_size``, so the encoder is
pretrained at the resolution it will see. ``offenc-bench run`` pretrains a missing checkpoint first, into
``OUT/checkpoints/<scheme>-<hash>.pt`` where the hash covers the data's fingerprint and the resolved
configuration, so a rerun (or another suite with the same block) reuses it.

Every error raised here is a :class:`SuiteError` whose message names the file, the line, the field and
what is allowed.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import yaml
from pydantic import ValidationError

from offenc_bench.plugins import PluginError, PluginRegistry, is_class_path, unknown_name_message
from offenc_bench.safe_io import SUITE_LIMIT, UnsafeInputError, read_text
from offenc_bench.suite.errors import (
    ALLOWED_TOP,
    SuiteError,
    describe_error,
    field_path,
    file_line,
    line_index,
    load_yaml,
)
from offenc_bench.suite.overrides import apply_overrides, parse_overrides
from offenc_bench.suite.routes import RouteFileError, load_routes, resolve_route_file
from offenc_bench.suite.runs import Suite
from offenc_bench.suite.schema import UNION_TAGS, SuiteConfig


def load_suite(
    path: str | Path, overrides: Iterable[str] = (), registry: PluginRegistry | None = None
) -> Suite:
    """Read, override, validate and resolve a suite; raise :class:`SuiteError` on any problem.

    With a ``registry``, plugin names and algorithm option keys are checked against what is installed.
    """
    path = Path(path)
    try:
        text = read_text(path, SUITE_LIMIT, "the suite")
    except OSError as err:
        raise SuiteError(f"{path}: cannot read suite file ({err.strerror or err})") from None
    except UnsafeInputError as err:
        raise SuiteError(str(err)) from None
    try:
        data = load_yaml(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark else str(path)
        raise SuiteError(f"{where}: not valid YAML: {getattr(err, 'problem', err)}") from None
    if not isinstance(data, dict):
        raise SuiteError(f"{path}: a suite is a YAML mapping with keys {ALLOWED_TOP}")
    parsed = parse_overrides(overrides)
    data = apply_overrides(data, parsed)
    lines = line_index(text)
    for keys, _ in parsed:  # a value given on the command line is blamed on its --set, not on a line
        lines[tuple(int(k) if k.isdigit() else k for k in keys)] = f"--set {'.'.join(keys)}"
    try:
        config = SuiteConfig.model_validate(data)
    except ValidationError as err:
        problems = []
        for e in err.errors():
            loc = tuple(part for part in e["loc"] if part not in UNION_TAGS)
            problems.append(f"{file_line(path, lines, loc)}: {field_path(loc)}: {describe_error(e)}")
        raise SuiteError("invalid suite:\n  " + "\n  ".join(problems)) from None

    def fail(loc: Sequence[str | int], message: str) -> SuiteError:
        return SuiteError(f"{file_line(path, lines, loc)}: {field_path(loc)}: {message}")

    try:
        route_file = resolve_route_file(config.routes.file, relative_to=path.parent)
        available = load_routes(route_file)
    except RouteFileError as err:
        raise fail(("routes", "file"), str(err)) from None
    for i, route_id in enumerate(config.routes.ids):
        if route_id not in available:
            raise fail(
                ("routes", "ids", i),
                f"route {route_id!r} is not in {route_file.name}; it has ids {', '.join(available)}",
            )
    routes = tuple(available[i] for i in config.routes.ids)
    pairs = [(e.name, h.name) for e in config.encoders for h in config.heads]
    for i, rule in enumerate(config.exclude):
        if not any(rule.matches(*pair) for pair in pairs):
            raise fail(("exclude", i), f"{{encoder: {rule.encoder}, head: {rule.head}}} matches no encoder x head "
                                       "pair of this suite; remove the rule or fix its names")
    if config.exclude and not any(config.runs_pair(*pair) for pair in pairs):
        raise fail(("exclude",), "these rules remove every encoder x head pair; nothing would run")
    for i, control in enumerate(config.controls):
        pair = (control.encoder.name, control.head.name)
        if (pair in pairs and config.runs_pair(*pair)) or pair in [
                (c.encoder.name, c.head.name) for c in config.controls[:i]]:
            raise fail(("controls", i), f"{pair[0]} x {pair[1]} is already a row of this suite; a cell runs once")

    head_names = [h.name for h in config.heads] + [c.head.name for c in config.controls]
    for i, rule in enumerate(config.algorithm.head_options):
        if not any(rule.matches(name) for name in head_names):
            changed = [".".join(keys) for keys, _ in parsed if keys[0] in ("heads", "controls")]
            fix = (f"; the heads were changed by --set {', '.join(changed)}: drop the rules too with "
                   "--set algorithm.head_options=[]" if changed else "; remove the rule or fix the pattern")
            raise fail(("algorithm", "head_options", i, "heads"),
                       f"{rule.heads!r} matches no head of this suite (heads: "
                       f"{', '.join(dict.fromkeys(head_names))}){fix}")
    algorithm_options = dict(config.algorithm.options)
    if registry is not None:
        checks = [("env", config.env.name, ("env", "name"))]
        checks += [("encoder", e.name, ("encoders", i)) for i, e in enumerate(config.encoders)]
        checks += [("head", h.name, ("heads", i)) for i, h in enumerate(config.heads)]
        checks += [(kind, getattr(c, kind).name, ("controls", i, kind))
                   for i, c in enumerate(config.controls) for kind in ("encoder", "head")]
        checks += [("algorithm", config.algorithm.name, ("algorithm", "name"))]
        heads = [(("heads", j), h) for j, h in enumerate(config.heads)]
        heads += [(("controls", i, "head"), c.head) for i, c in enumerate(config.controls)]
        for loc, head in heads:
            if head.options:  # HeadSpec takes none: they would be silently dropped
                raise fail((*loc, "options"), f"head {head.name!r} takes no options (a head's sizes are its "
                           "name, e.g. avg2d_s or avg2d_xl); remove them, or register a head with those "
                           "settings under a name of its own")
        for kind, name, loc in checks:
            if is_class_path(name):  # imported here, so a bad one is blamed on its line
                try:
                    registry.get(kind, name)
                except PluginError as err:
                    raise fail(loc, str(err)) from None
            elif name not in registry.entries[kind]:
                raise fail(loc, unknown_name_message(kind, name, registry.names(kind)))
        defaults = dict(registry.get("algorithm", config.algorithm.name).defaults)
        keys = [(("algorithm", "options", key), key) for key in algorithm_options]
        keys += [(("algorithm", "head_options", i, "options", key), key)
                 for i, rule in enumerate(config.algorithm.head_options) for key in rule.options]
        for loc, key in keys:
            if key not in defaults:
                raise fail(loc, unknown_name_message(f"{config.algorithm.name} option", key, defaults))
        algorithm_options = {**defaults, **algorithm_options}
    return Suite(config, path, routes, route_file, algorithm_options, lines)
