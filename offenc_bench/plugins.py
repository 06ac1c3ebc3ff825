"""Load plugins through entry points and keep the registry of named encoders, heads, envs and algorithms.

Built-in plugins and third-party plugins load the same way: every module listed under the
``offenc_bench`` entry-point group is imported and registered with a pluggy ``PluginManager``; then each
``register_*`` hook implementation is called with a ``register`` callable bound to the distribution that
provided it, so the registry knows where every name came from.

Set ``OFFENC_BENCH_PLUGINS`` to a comma-separated list of distribution names to load only those (the
built-in ``offenc-bench`` distribution always loads); set it to the empty string for built-ins only.
"""

from __future__ import annotations

import difflib
import importlib.metadata as md
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

import pluggy

from offenc_bench import hookspecs
from offenc_bench.contracts import KINDS, SPEC_TYPES, Spec

BUILTIN_DISTRIBUTION = "offenc-bench"
PLUGINS_ENV_VAR = "OFFENC_BENCH_PLUGINS"


class PluginError(RuntimeError):
    """A plugin registered something invalid, or two plugins registered the same name."""


class UnknownPluginError(LookupError):
    """A name that no loaded plugin registered; the message lists what exists and the closest match."""


@dataclass(frozen=True)
class Registered:
    """A registered spec with where it came from."""

    kind: str
    spec: Spec
    plugin: str
    distribution: str
    version: str

    @property
    def name(self) -> str:
        return self.spec.name


@dataclass(frozen=True)
class LoadFailure:
    """A plugin module that could not be imported or whose hook raised."""

    plugin: str
    distribution: str
    error: str


@dataclass
class PluginRegistry:
    """All specs registered by the loaded plugins, by kind and name."""

    entries: dict[str, dict[str, Registered]] = field(default_factory=lambda: {k: {} for k in KINDS})
    failures: list[LoadFailure] = field(default_factory=list)

    def get(self, kind: str, name: str) -> Any:
        """The spec of ``kind`` registered as ``name``; :class:`UnknownPluginError` lists what exists."""
        try:
            return self.entries[kind][name].spec
        except KeyError:
            raise UnknownPluginError(unknown_name_message(kind, name, self.names(kind))) from None

    def names(self, kind: str) -> list[str]:
        """Registered names of one kind, sorted."""
        return sorted(self.entries[kind])

    def all(self) -> list[Registered]:
        """Every registered spec, grouped by kind then name."""
        return [self.entries[k][n] for k in KINDS for n in sorted(self.entries[k])]

    def add(self, kind: str, spec: Any, plugin: str, distribution: str, version: str) -> None:
        expected = SPEC_TYPES[kind]
        if not isinstance(spec, expected):
            raise PluginError(
                f"plugin {plugin!r} ({distribution}) registered {spec!r} as a {kind}; "
                f"register a {expected.__name__} instance"
            )
        existing = self.entries[kind].get(spec.name)
        if existing is not None:
            raise PluginError(
                f"{kind} name {spec.name!r} is registered twice: by plugin {existing.plugin!r} "
                f"(distribution {existing.distribution}) and by plugin {plugin!r} (distribution {distribution}); "
                f"uninstall one of them or restrict loading with {PLUGINS_ENV_VAR}"
            )
        self.entries[kind][spec.name] = Registered(kind, spec, plugin, distribution, version)


def unknown_name_message(kind: str, name: str, known: Iterable[str]) -> str:
    """``unknown encoder 'byl'; did you mean 'byol'? available: ...``"""
    known = sorted(known)
    close = difflib.get_close_matches(name, known, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return f"unknown {kind} {name!r}{hint} (available: {', '.join(known) or 'none'})"


def _allowed_distributions() -> set[str] | None:
    value = os.environ.get(PLUGINS_ENV_VAR)
    if value is None:
        return None
    return {BUILTIN_DISTRIBUTION} | {d.strip() for d in value.split(",") if d.strip()}


def _entry_points() -> list[tuple[md.EntryPoint, str, str]]:
    """(entry point, distribution name, version) for the ``offenc_bench`` group, filtered by the env var."""
    allowed = _allowed_distributions()
    found = []
    for dist in md.distributions():
        dist_name = dist.metadata["Name"]
        for ep in dist.entry_points:
            if ep.group != hookspecs.PROJECT_NAME:
                continue
            if allowed is not None and dist_name not in allowed:
                continue
            found.append((ep, dist_name, dist.version))
    # Several copies of one distribution can be visible (an editable install and a build dir): keep one.
    unique = {(ep.name, ep.value): (ep, d, v) for ep, d, v in found}
    return sorted(unique.values(), key=lambda item: (item[1] != BUILTIN_DISTRIBUTION, item[1], item[0].name))


def build_registry(modules: Iterable[tuple[ModuleType | object, str, str, str]] | None = None) -> PluginRegistry:
    """Import plugins and collect their registrations.

    Args:
        modules: ``(module, plugin name, distribution, version)`` to register instead of the installed
            entry points (tests and embedders use this); ``None`` loads the entry points.

    A module that fails to import, or whose hook raises, is recorded in ``registry.failures`` and the rest
    keep working. Duplicate names raise :class:`PluginError`.
    """
    pm = pluggy.PluginManager(hookspecs.PROJECT_NAME)
    pm.add_hookspecs(hookspecs)
    registry = PluginRegistry()
    origin: dict[str, tuple[str, str]] = {}
    if modules is None:
        for ep, dist, version in _entry_points():
            try:
                module = ep.load()
            except Exception as err:  # a broken third-party plugin must not take the others down
                registry.failures.append(LoadFailure(ep.name, dist, f"{type(err).__name__}: {err}"))
                continue
            pm.register(module, name=ep.name)
            origin[ep.name] = (dist, version)
    else:
        for module, name, dist, version in modules:
            pm.register(module, name=name)
            origin[name] = (dist, version)

    for hook_name, kind in hookspecs.HOOK_KINDS.items():
        hook = getattr(pm.hook, hook_name)
        for impl in hook.get_hookimpls():
            dist, version = origin.get(impl.plugin_name, ("unknown", "unknown"))

            def register(spec: Any, _plugin: str = impl.plugin_name, _dist: str = dist, _v: str = version) -> None:
                registry.add(kind, spec, _plugin, _dist, _v)

            try:
                impl.function(register=register)
            except PluginError:
                raise
            except Exception as err:
                registry.failures.append(LoadFailure(impl.plugin_name, dist, f"{type(err).__name__}: {err}"))
    return registry


_REGISTRY: PluginRegistry | None = None


def get_registry(refresh: bool = False) -> PluginRegistry:
    """The process-wide registry of installed plugins (loaded once)."""
    global _REGISTRY
    if _REGISTRY is None or refresh:
        _REGISTRY = build_registry()
    return _REGISTRY
