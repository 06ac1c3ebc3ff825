"""``--set dotted.key=value``: parsed (the value as YAML) and applied to a suite's data before it is
validated, so an override is checked like the line it replaces."""

from __future__ import annotations

import copy
from collections.abc import Iterable, Sequence
from typing import Any

import yaml

from offenc_bench.suite.errors import SuiteError, load_yaml


def parse_overrides(overrides: Iterable[str]) -> list[tuple[list[str], Any]]:
    """Parse ``--set dotted.key=yaml_value`` strings into (path, value) pairs."""
    parsed = []
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip() or any(not part for part in key.split(".")):
            raise SuiteError(
                f"--set {item!r}: expected dotted.key=value, for example --set budget.episodes=20 "
                "or --set env.options.image_size=32"
            )
        try:
            value = load_yaml(raw) if raw.strip() else ""
        except yaml.YAMLError as err:
            raise SuiteError(f"--set {item!r}: the value is not valid YAML ({err})") from None
        parsed.append((key.strip().split("."), value))
    return parsed


def apply_overrides(data: dict[str, Any], overrides: Sequence[tuple[list[str], Any]]) -> dict[str, Any]:
    """Return a copy of ``data`` with each (path, value) set; list items are addressed by index."""
    data = copy.deepcopy(data)
    for path, value in overrides:
        node: Any = data
        for depth, part in enumerate(path):
            last = depth == len(path) - 1
            where = ".".join(path[: depth + 1])
            if isinstance(node, list):
                if not part.isdigit() or int(part) >= len(node):
                    raise SuiteError(
                        f"--set {'.'.join(path)}: {where!r} indexes a list of {len(node)} item(s); "
                        f"use an index 0..{len(node) - 1}"
                    )
                index = int(part)
                if last:
                    node[index] = value
                else:
                    if isinstance(node[index], str):  # a bare plugin name grows into {name, options}
                        node[index] = {"name": node[index]}
                    node = node[index]
            elif isinstance(node, dict):
                if last:
                    node[part] = value
                else:
                    node = node.setdefault(part, {})
            else:
                parent = ".".join(path[:depth])
                raise SuiteError(
                    f"--set {'.'.join(path)}: {parent!r} is a {type(node).__name__}, not a mapping or list"
                )
    return data
