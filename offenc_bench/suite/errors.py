"""How a suite's mistakes read: :class:`SuiteError`, the YAML loader (YAML 1.2 floats, a key written twice
refused), and the wording of a validation error as ``file:line: field: what is wrong and what is
allowed``."""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel

from offenc_bench.suite.schema import SuiteConfig


class SuiteError(ValueError):
    """A suite that cannot run; the message says where (file:line, field) and how to fix it."""


class _SuiteLoader(yaml.SafeLoader):
    """PyYAML's safe loader, reading ``3e-4`` as a float as YAML 1.2 does (PyYAML's 1.1 needs ``3.0e-4``),
    and refusing a key written twice in one mapping (PyYAML keeps the last silently; YAML forbids it)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, Any] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            try:
                first = seen.setdefault(key, key_node)
            except TypeError:  # an unhashable key: let PyYAML's own error say so
                continue
            if first is not key_node:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} appears twice in one mapping (first on line "
                    f"{first.start_mark.line + 1}); keep one", key_node.start_mark)
        return super().construct_mapping(node, deep=deep)


_SuiteLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


#: A suite expands to at most this many YAML values, aliases (``*name``) counted each time they are used: a
#: few lines of nested aliases (an "alias bomb") would otherwise expand to billions in the checks after.
MAX_YAML_VALUES = 100_000


class YamlTooLargeError(yaml.YAMLError):
    """A YAML document that expands, through its aliases, to more than :data:`MAX_YAML_VALUES` values."""

    def __init__(self, count: int) -> None:
        self.problem = (f"it expands to more than {MAX_YAML_VALUES:,} values through its aliases (&name / *name) "
                        "(a suite has a few hundred); write the values out, or use fewer nested aliases")
        super().__init__(self.problem)


def expanded_values(root: yaml.Node | None, limit: int = MAX_YAML_VALUES) -> int:
    """How many values the document ``root`` expands to, each alias counted where it is used; counted once
    per node (a memo), so a bomb is measured in the time of its few lines. Stops above ``limit``."""
    sizes: dict[int, int] = {}

    def size(node: yaml.Node) -> int:
        if id(node) in sizes:
            return sizes[id(node)]
        sizes[id(node)] = 1  # a node that contains itself (a recursive alias) counts once
        if isinstance(node, yaml.MappingNode):
            total = 1 + sum(size(k) + size(v) for k, v in node.value)
        elif isinstance(node, yaml.SequenceNode):
            total = 1 + sum(size(child) for child in node.value)
        else:
            total = 1
        sizes[id(node)] = min(total, limit + 1)
        return sizes[id(node)]

    return 0 if root is None else size(root)


def load_yaml(text: str) -> Any:
    """The suite's YAML (the safe loader), refused with :class:`YamlTooLargeError` when its aliases expand
    it beyond :data:`MAX_YAML_VALUES` values."""
    count = expanded_values(yaml.compose(text, Loader=_SuiteLoader))
    if count > MAX_YAML_VALUES:
        raise YamlTooLargeError(count)
    return yaml.load(text, Loader=_SuiteLoader)  # noqa: S506 - a SafeLoader subclass


def line_index(text: str) -> dict[tuple[str | int, ...], int | str]:
    """Map each key path in a YAML document to its 1-based line, for error messages."""
    lines: dict[tuple[str | int, ...], int | str] = {}

    def walk(node: yaml.Node, path: tuple[str | int, ...]) -> None:
        lines[path] = node.start_mark.line + 1
        if isinstance(node, yaml.MappingNode):
            for key, child in node.value:
                walk(child, (*path, key.value))
                lines[(*path, key.value)] = key.start_mark.line + 1
        elif isinstance(node, yaml.SequenceNode):
            for i, child in enumerate(node.value):
                walk(child, (*path, i))

    try:
        root = yaml.compose(text, Loader=_SuiteLoader)
    except yaml.YAMLError:
        return lines
    if root is not None:
        walk(root, ())
    return lines


def file_line(path: Path, lines: dict[tuple[str | int, ...], int | str], loc: Sequence[str | int]) -> str:
    """``suite.yaml:12`` for the deepest part of ``loc`` that the file has, or ``suite.yaml (--set a.b)``
    where that part was set on the command line."""
    loc = tuple(loc)
    for end in range(len(loc), 0, -1):  # a value given by --set replaces what the file had there
        if isinstance(lines.get(loc[:end]), str):
            return f"{path} ({lines[loc[:end]]})"
    for end in range(len(loc), -1, -1):
        line = lines.get(loc[:end])
        if line is not None and not isinstance(line, str):
            # a field the file has, with something inside it given by --set: name both
            inside = [v for k, v in lines.items() if isinstance(v, str) and k[:len(loc)] == loc and loc]
            return f"{path}:{line}" + (f" ({', '.join(inside)})" if inside else "")
    return str(path)


def field_path(loc: Sequence[str | int]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


ALLOWED_TOP = ", ".join(SuiteConfig.model_fields)


def describe_error(err: dict[str, Any]) -> str:
    """One pydantic error in words a suite author acts on."""
    kind, loc = err["type"], err["loc"]
    if kind == "extra_forbidden":
        parent_model = model_at(loc[:-1])
        allowed = ", ".join(parent_model.model_fields) if parent_model else ALLOWED_TOP
        return f"unknown key {loc[-1]!r}; allowed here: {allowed}"
    if kind == "missing":
        return "required field is missing"
    return f"{err['msg']} (got {err.get('input')!r})"


def model_at(loc: Sequence[str | int]) -> type[BaseModel] | None:
    model: type[BaseModel] | None = SuiteConfig
    for part in loc:
        if isinstance(part, int) or model is None:
            continue
        field = model.model_fields.get(part)
        if field is None:
            return None
        annotation = field.annotation
        args = getattr(annotation, "__args__", ())
        candidates = [annotation, *args]
        model = next((c for c in candidates if isinstance(c, type) and issubclass(c, BaseModel)), None)
    return model
