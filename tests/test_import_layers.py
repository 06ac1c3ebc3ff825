"""The package's stages stack: no import cycle between its modules, and the run record's readers and
owner (report/, results/) import nothing from the stage that writes records (run/)."""

from __future__ import annotations

import ast
from pathlib import Path

import offenc_bench

PACKAGE = Path(offenc_bench.__file__).parent


def import_graph() -> dict[str, set[str]]:
    """Module -> the package's modules it imports, at module level or inside functions alike."""
    modules = {}
    for path in PACKAGE.rglob("*.py"):
        parts = ("offenc_bench", *path.relative_to(PACKAGE).with_suffix("").parts)
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("offenc_bench"):
                found.add(node.module)
                found.update(f"{node.module}.{alias.name}" for alias in node.names)
            elif isinstance(node, ast.Import):
                found.update(alias.name for alias in node.names if alias.name.startswith("offenc_bench"))
        graph[name] = {m for m in found if m in modules and m != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_package_has_no_import_cycle():
    assert cycles(import_graph()) == []


def test_the_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_report_and_results_import_nothing_from_run_and_results_nothing_from_report():
    graph = import_graph()
    upward = sorted((module, target) for module, targets in graph.items() for target in targets
                    if (module.startswith(("offenc_bench.report", "offenc_bench.results"))
                        and target.startswith("offenc_bench.run"))
                    or (module.startswith("offenc_bench.results") and target.startswith("offenc_bench.report")))
    assert upward == []


#: The stages from the bottom up: a module may import from its own stage and those below it. The
#: foundation (contracts, hooks, options, the package's public names) is imported by everything; the
#: pipeline's stages follow the data path; the facades that plugins and users import (plugin_utils,
#: testing) and the command line sit on top.
STAGES = (
    ("offenc_bench.usage", "offenc_bench.console", "offenc_bench.options", "offenc_bench.locking",
     "offenc_bench.machine", "offenc_bench.safe_io", "offenc_bench.contracts", "offenc_bench.hookspecs", "offenc_bench",
     "offenc_bench.plugins"),
    ("offenc_bench.data",),
    ("offenc_bench.suite",),
    ("offenc_bench.route_env",),
    ("offenc_bench.results",),
    ("offenc_bench.pretrain",),
    ("offenc_bench.rl",),
    ("offenc_bench.report",),
    ("offenc_bench.run",),
    ("offenc_bench.plugin_utils", "offenc_bench.testing"),
    ("offenc_bench.cli", "offenc_bench.__main__"),
)
#: The one import that still climbs: contracts.py names the recorder contract's type (under
#: ``TYPE_CHECKING`` only) that data/recording.py defines. At most 2 may.
KNOWN_UPWARD = [("offenc_bench.contracts", "offenc_bench.data.recording")]


def stage_of(module: str) -> int:
    """The index in :data:`STAGES` of the longest prefix naming ``module``'s stage."""
    best, length = None, -1
    for index, prefixes in enumerate(STAGES):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > length:
                best, length = index, len(prefix)
    if best is None:
        raise AssertionError(f"{module} is in no stage of STAGES: add it")
    return best


def upward_imports(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    return sorted((module, target) for module, targets in graph.items() for target in targets
                  if stage_of(target) > stage_of(module))


def test_the_stages_stack_with_at_most_two_imports_climbing():
    upward = upward_imports(import_graph())
    assert upward == KNOWN_UPWARD
    assert len(upward) <= 2


def test_the_stage_check_finds_a_climbing_import():
    graph = {"offenc_bench.data.corpus": {"offenc_bench.run.probe.linear"}, "offenc_bench.run.probe.linear": {"offenc_bench.data"}}
    assert upward_imports(graph) == [("offenc_bench.data.corpus", "offenc_bench.run.probe.linear")]
