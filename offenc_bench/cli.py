"""The ``offenc-bench`` command line: ``run``, ``validate``, ``plugins``.

Bad input (a suite error, an unknown plugin, a bad ``--set``) prints one message naming the file, the
field and the fix, and exits with status 2 before any work starts.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

# Set before anything imports pygame or GitPython (through highway-env and rsl-rl): pygame's `dummy`
# video driver renders black frames, and GitPython refuses to import where no git binary is found.
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from offenc_bench.plugins import PluginError, get_registry  # noqa: E402
from offenc_bench.suite import SuiteError, load_suite  # noqa: E402

EXIT_USAGE = 2
console = Console(stderr=True)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="offenc-bench",
        description="Score offline-trained video encoders x heads x RL algorithms on driving routes.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = commands.add_parser("run", help="run a suite: train every encoder x head x seed, write results",
                              description="Run every entry of a suite; finished runs are skipped.")
    run.add_argument("suite", type=Path, help="suite YAML file, e.g. suites/quick.yaml")
    run.add_argument("--out", type=Path, default=Path("runs"), help="results directory (default: runs)")
    run.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                     help="override a suite field, e.g. --set budget.episodes=20 (YAML value; repeatable)")
    run.add_argument("--device", default="cpu", help="torch device for encoder and PPO (default: cpu)")
    run.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: all cores)")

    validate = commands.add_parser("validate", help="check a suite without running it",
                                   description="Validate a suite: schema, routes, plugin names, and one "
                                               "build of the env, every encoder and every head.")
    validate.add_argument("suite", type=Path)
    validate.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")

    plugins = commands.add_parser("plugins", help="list installed plugins",
                                  description="List every registered encoder, head, env and algorithm.")
    plugins.add_argument("--json", action="store_true", help="print a JSON list instead of a table")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        registry = get_registry()
    except PluginError as err:
        console.print(f"[red]error:[/] {err}")
        return EXIT_USAGE
    for failure in registry.failures:
        console.print(f"[yellow]warning:[/] plugin {failure.plugin!r} from {failure.distribution} "
                      f"failed to load: {failure.error}")
    try:
        if args.command == "plugins":
            return _plugins(registry, args.json)
        if args.command == "validate":
            return _validate(registry, args)
        return _run(registry, args)
    except SuiteError as err:
        console.print(f"[red]error:[/] {err}", highlight=False)
        return EXIT_USAGE


def _plugins(registry, as_json: bool) -> int:
    entries = registry.all()
    if as_json:
        print(json.dumps([{"name": e.name, "kind": e.kind, "distribution": e.distribution,
                           "version": e.version, "plugin": e.plugin, "description": e.spec.description}
                          for e in entries], indent=2))
        return 0
    table = Table(title="offenc-bench plugins")
    for column in ("kind", "name", "description", "distribution", "version"):
        table.add_column(column)
    for e in entries:
        table.add_row(e.kind, e.name, e.spec.description, e.distribution, e.version)
    Console().print(table)
    return 0


def _validate(registry, args) -> int:
    from offenc_bench.harness import check_suite

    suite = load_suite(args.suite, args.overrides, registry)
    found = check_suite(suite, registry)
    runs = suite.runs()
    print(f"{args.suite}: valid suite {suite.config.suite!r}: {len(runs)} runs "
          f"({len(suite.config.encoders)} encoders x {len(suite.config.heads)} heads x "
          f"{len(suite.config.seeds)} seeds) on {suite.config.env.name}, routes "
          f"{', '.join(suite.config.routes.ids)}")
    print(f"  frame {tuple(found['frame_shape'])}")
    for name, shapes in found["encoders"].items():
        print(f"  encoder {name}: " + ", ".join(f"{k} {tuple(v)}" for k, v in shapes.items()))
    return 0


def _run(registry, args) -> int:
    import torch

    from offenc_bench.runner import run_suite

    if args.threads:
        torch.set_num_threads(args.threads)
    suite = load_suite(args.suite, args.overrides, registry)
    run_suite(suite, registry, args.out, device=args.device)
    return 0


if __name__ == "__main__":
    sys.exit(main())
