"""The one option-table validator every plugin uses, so a bad option reads the same in every plugin.

A plugin declares its options as a table, name -> :class:`Option` (made with :func:`int_option`,
:func:`number_option`, :func:`flag_option`, :func:`choice_option` or :func:`text_option`), and calls
:func:`validate_options` on what a suite gave (plugins import all of these from
:mod:`offenc_bench.plugin_utils`)::

    TABLE = {"width": int_option(8, low=1), "momentum": number_option(0.99, low=0, high=1),
             "norm": choice_option("batch", ("batch", "group"))}
    resolved = validate_options("moco", TABLE, options)        # every option, defaults filled in

Every error is a ``ValueError`` in one of two wordings (the suite loader adds the file, line and field):

* ``unknown moco option 'widht'; did you mean 'width'? (allowed: width, momentum, norm)``
* ``moco option 'momentum' must be a number in [0, 1], got 1.5``

Booleans are never numbers (``True`` is an ``int`` in Python, never a width), integers reject fractions
(``2.0`` is accepted as 2), numbers must be finite, and ``nullable`` options also take ``None``.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Option", "check_value", "choice_option", "flag_option", "int_option", "number_option", "text_option",
           "unknown_option", "validate_options"]


@dataclass(frozen=True)
class Option:
    """One option: its default and what values it allows (see the module docstring's constructors)."""

    default: Any
    kind: str  # "integer", "number", "flag", "choice" or "text"
    low: float | None = None
    high: float | None = None
    above: float | None = None  # exclusive lower bound ("a positive number": above=0)
    choices: tuple[Any, ...] = ()
    nullable: bool = False
    odd: bool = False
    note: str = ""  # what a value means, added to the requirement: "(0: no queue)"

    def requirement(self) -> str:
        """What a valid value is, in the words the error uses: ``an integer in [16, 512]``."""
        if self.kind == "flag":
            words = "true or false"
        elif self.kind == "choice":
            words = "one of " + ", ".join(repr(c) for c in self.choices)
        elif self.kind == "text":
            words = "a string"
        else:
            noun = ("odd " if self.odd else "") + ("integer" if self.kind == "integer" else "number")
            article = "an" if noun[0] in "aeiou" else "a"
            if (self.above == 0 or (self.kind == "integer" and self.low == 1)) and self.high is None:
                words = f"a positive {noun}"
            elif self.low is not None and self.high is not None:
                words = f"{article} {noun} in [{self.low:g}, {self.high:g}]"
            elif self.above is not None:
                words = f"{article} {noun} > {self.above:g}"
            elif self.low is not None:
                words = f"{article} {noun} >= {self.low:g}"
            elif self.high is not None:
                words = f"{article} {noun} <= {self.high:g}"
            else:
                words = f"{article} {noun}"
        if self.nullable:
            words += " or null"
        return f"{words} {self.note}" if self.note else words

    def accepts(self, value: Any) -> bool:
        """True when ``value`` is allowed."""
        if value is None:
            return self.nullable
        if self.kind == "flag":
            return isinstance(value, (bool, np.bool_))
        if self.kind == "choice":
            return any(value == c and type(value) is type(c) for c in self.choices)
        if self.kind == "text":
            return isinstance(value, str)
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
            return False
        if not math.isfinite(value):
            return False
        if self.kind == "integer" and not float(value).is_integer():
            return False
        if self.odd and int(value) % 2 == 0:
            return False
        if self.low is not None and value < self.low:
            return False
        if self.high is not None and value > self.high:
            return False
        return self.above is None or value > self.above

    def convert(self, value: Any) -> Any:
        """An accepted value as the plain Python type the plugin computes with."""
        if value is None:
            return None
        if self.kind == "integer":
            return int(value)
        if self.kind == "number":
            return float(value)
        if self.kind == "flag":
            return bool(value)
        return value


def int_option(default: int | None, low: float | None = None, high: float | None = None, *, odd: bool = False,
            nullable: bool = False, note: str = "") -> Option:
    """An integer option (``2.0`` counts as 2) in the closed range ``[low, high]`` (either end open-ended)."""
    return Option(default, "integer", low=low, high=high, odd=odd, nullable=nullable, note=note)


def number_option(default: float | None, low: float | None = None, high: float | None = None, *,
           above: float | None = None, nullable: bool = False, note: str = "") -> Option:
    """A finite number in ``[low, high]``; ``above``: an exclusive lower bound (``above=0``: positive)."""
    return Option(default, "number", low=low, high=high, above=above, nullable=nullable, note=note)


def flag_option(default: bool) -> Option:
    """``true`` or ``false``."""
    return Option(default, "flag")


def choice_option(default: Any, choices: Sequence[Any], *, nullable: bool = False) -> Option:
    """One of ``choices`` (compared by value and type: ``1`` is not ``"1"``)."""
    return Option(default, "choice", choices=tuple(choices), nullable=nullable)


def text_option(default: str | None, *, nullable: bool = False) -> Option:
    """Any string."""
    return Option(default, "text", nullable=nullable)


def unknown_option(owner: str, name: str, known: Iterable[str]) -> str:
    """``unknown <owner> option 'x'; did you mean 'y'? (allowed: ...)``: the wording for a name no table has."""
    known = list(known)
    close = difflib.get_close_matches(str(name), known, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return f"unknown {owner} option {name!r}{hint} (allowed: {', '.join(known) or 'none'})"


def check_value(owner: str, name: str, option: Option, value: Any) -> Any:
    """``value`` converted, or ``ValueError``: ``<owner> option 'name' must be <requirement>, got <value>``."""
    if not option.accepts(value):
        raise ValueError(f"{owner} option {name!r} must be {option.requirement()}, got {value!r}")
    return option.convert(value)


def validate_options(owner: str, table: Mapping[str, Option], options: Mapping[str, Any],
             defaults: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Every option of ``table`` (in table order): ``options`` over ``defaults`` over the table's defaults,
    each checked. ``owner`` names the plugin in the errors (``"moco"``, ``"env 'highway'"``); the first
    unknown name or bad value raises ``ValueError`` in the module docstring's wording."""
    for name in options:
        if name not in table:
            raise ValueError(unknown_option(owner, name, table))
    merged = {name: option.default for name, option in table.items()}
    merged.update(defaults or {})
    merged.update(options)
    return {name: check_value(owner, name, table[name], merged[name]) for name in table}
