"""The public plugin surface: ``offenc_bench`` (specs, ``hookimpl``) and ``offenc_bench.plugin_utils``
(helpers), and the route-env kit ``offenc_bench.route_env``. Built-in plugins import nothing else from the
core, so a third party has everything they have."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import offenc_bench
import offenc_bench.plugin_utils as plugin_utils

PLUGINS = Path(__file__).resolve().parents[1] / "plugins" / "offenc_bench_plugins"
PUBLIC = {"offenc_bench", "offenc_bench.plugin_utils"}
#: Public packages whose every module is API (documented for env plugins): the route-env kit.
PUBLIC_PACKAGES = ("offenc_bench.route_env",)


def core_imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every ``offenc_bench`` import in a file (``offenc_bench_plugins`` is not core)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        elif isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        else:
            continue
        found += [(node.lineno, n) for n in names if n == "offenc_bench" or n.startswith("offenc_bench.")]
    return found


def test_built_in_plugins_import_only_the_public_surface():
    offenders = [f"{path.relative_to(PLUGINS.parent)}:{line}: {module}"
                 for path in sorted(PLUGINS.rglob("*.py")) for line, module in core_imports(path)
                 if module not in PUBLIC and not module.startswith(PUBLIC_PACKAGES)]
    assert offenders == [], "import these through offenc_bench.plugin_utils (and list them there):\n" + "\n".join(
        offenders)


def test_the_scan_sees_a_private_import(tmp_path):
    sample = tmp_path / "plugin.py"
    sample.write_text("from offenc_bench.pretrain.loop import ema_copy\nimport offenc_bench.rl.vecenv\n"
                      "from offenc_bench.plugin_utils import Route\nfrom offenc_bench_plugins.envs import common\n")
    assert core_imports(sample) == [(1, "offenc_bench.pretrain.loop"), (2, "offenc_bench.rl.vecenv"),
                                    (3, "offenc_bench.plugin_utils")]


def test_every_public_name_exists_and_is_documented():
    for name in plugin_utils.__all__:
        value = getattr(plugin_utils, name)
        if inspect.isfunction(value) or inspect.isclass(value):  # not constants and type aliases
            assert (value.__doc__ or "").strip(), f"offenc_bench.plugin_utils.{name} has no docstring"
        assert name in plugin_utils.__doc__, f"{name} is not described in plugin_utils' docstring"
    for name in offenc_bench.__all__:
        assert hasattr(offenc_bench, name)
