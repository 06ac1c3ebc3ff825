"""Load plugins through entry points and keep the registry of named encoders, heads, envs and algorithms.

Built-in plugins and third-party plugins load the same way: every module listed under the
``offenc_bench`` entry-point group is imported and registered with a pluggy ``PluginManager``; then each
``register_*`` hook implementation is called with a ``register`` callable bound to the distribution that
provided it, so the registry knows where every name came from.

Set ``OFFENC_BENCH_PLUGINS`` to a comma-separated list of distribution names to load only those (the
built-in ``offenc-bench`` distribution always loads); set it to the empty string for built-ins only.

**Class paths.** Where a suite names a plugin, it may instead give ``package.module:attribute``: an
attribute that is a spec of the right kind (``EncoderSpec`` for an encoder, ...) or a function of no
arguments that returns one. :meth:`PluginRegistry.get` imports it on first use and registers it under that
path, so an encoder can be tried before it is packaged. Trust model: importing a module runs its code, as
installing a plugin does, so a suite with class paths is code; run only suites you trust. The allow-list
applies to class paths too: with ``OFFENC_BENCH_PLUGINS`` set, the module's top-level package must come
from a listed distribution (a module that belongs to no installed distribution, such as a folder on
``PYTHONPATH``, is refused), so a published result made under an allow-list ran no other code.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import importlib.metadata as md
import os
import re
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
    #: names registered twice (only with ``build_registry(strict=False)``; the first registration is kept)
    conflicts: list[str] = field(default_factory=list)

    def get(self, kind: str, name: str) -> Any:
        """The spec of ``kind`` registered as ``name``; :class:`UnknownPluginError` lists what exists.

        A ``package.module:attribute`` name is a class path: imported on first use (see the module
        docstring) and kept under that name; :class:`PluginError` says why one cannot be used."""
        if name not in self.entries[kind] and is_class_path(name):
            self.entries[kind][name] = load_class_path(kind, name)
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


_CLASS_PATH = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*")


def is_class_path(name: str) -> bool:
    """True for a plugin name written as a class path (it holds a ``:``)."""
    return ":" in name


def _distribution_of(module: str) -> tuple[str | None, str]:
    """The installed distribution that provides ``module``'s top-level package (None: none does) and its version."""
    names = md.packages_distributions().get(module.split(".")[0], [])
    if not names:
        return None, "unknown"
    try:
        return names[0], md.version(names[0])
    except md.PackageNotFoundError:
        return names[0], "unknown"


def load_class_path(kind: str, path: str) -> Registered:
    """Import the spec of ``kind`` that the class path ``path`` names (``package.module:attribute``: a spec,
    or a function of no arguments returning one), registered under ``path``. :class:`PluginError` names the
    path and the fix when it is malformed, refused by ``OFFENC_BENCH_PLUGINS``, fails to import, or is not a
    spec of ``kind``."""
    expected = SPEC_TYPES[kind]
    if not _CLASS_PATH.fullmatch(path):
        raise PluginError(f"{kind} {path!r} is not a class path; write package.module:attribute "
                          f"(an {expected.__name__}, or a function returning one), or an installed {kind} name")
    module_name, _, attribute = path.partition(":")
    dist, version = _distribution_of(module_name)
    allowed = _allowed_distributions()
    if allowed is not None and dist not in allowed:
        where = f"distribution {dist!r}" if dist else "no installed distribution"
        raise PluginError(
            f"{kind} {path!r}: {PLUGINS_ENV_VAR} allows only {', '.join(sorted(allowed))}, and module "
            f"{module_name!r} comes from {where}; add its distribution to {PLUGINS_ENV_VAR} (a local module: "
            f"pip install -e its folder first), or unset {PLUGINS_ENV_VAR}")
    try:
        target: Any = importlib.import_module(module_name)
    except Exception as err:  # any import-time error of someone else's module is theirs to fix
        raise PluginError(f"{kind} {path!r}: importing {module_name!r} failed ({type(err).__name__}: {err}); "
                          "put its folder on PYTHONPATH or pip install its package") from None
    for part in attribute.split("."):
        if not hasattr(target, part):
            raise PluginError(f"{kind} {path!r}: {getattr(target, '__name__', module_name)!r} has no attribute "
                              f"{part!r}; check the name after the ':'")
        target = getattr(target, part)
    spec = target
    if not isinstance(spec, expected) and callable(spec) and not isinstance(spec, type):
        try:
            spec = spec()
        except Exception as err:
            raise PluginError(f"{kind} {path!r}: calling it raised {type(err).__name__}: {err}") from None
    if not isinstance(spec, expected):
        raise PluginError(f"{kind} {path!r} is {type(spec).__name__} {spec!r:.80}; a class path must name an "
                          f"{expected.__name__} or a function of no arguments returning one")
    spec = dataclasses.replace(spec, name=path)  # one name everywhere: the suite's, the registry's, the tables'
    return Registered(kind, spec, plugin=path, distribution=dist or "(local module)", version=version)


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


def build_registry(modules: Iterable[tuple[ModuleType | object, str, str, str]] | None = None,
                   strict: bool = True) -> PluginRegistry:
    """Import plugins and collect their registrations.

    Args:
        modules: ``(module, plugin name, distribution, version)`` to register instead of the installed
            entry points (tests and embedders use this); ``None`` loads the entry points.
        strict: a name registered twice raises :class:`PluginError` (True), or is recorded in
            ``registry.conflicts`` and the first registration kept (False: for ``offenc-bench plugins``,
            which must still list what is installed to diagnose the clash).

    A module that fails to import, or whose hook raises, is recorded in ``registry.failures`` and the rest
    keep working.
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
                if not strict and getattr(spec, "name", None) in registry.entries[kind]:
                    try:
                        registry.add(kind, spec, _plugin, _dist, _v)  # raises, naming both sides
                    except PluginError as err:
                        registry.conflicts.append(str(err))
                    return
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
