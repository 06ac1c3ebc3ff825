"""``offenc-bench check-plugin NAME``: the conformance checks of :mod:`offenc_bench.testing` on an installed plugin."""

from __future__ import annotations

import argparse
from typing import Any

from rich.markup import escape

from offenc_bench.cli.common import console
from offenc_bench.plugins import PluginRegistry, unknown_name_message
from offenc_bench.usage import UsageError


def add_parser(commands: Any) -> None:
    """``offenc-bench check-plugin``'s arguments."""
    parser = commands.add_parser("check-plugin", help="run the conformance checks on an installed plugin",
                                description="Check that the plugin(s) registered under NAME keep the "
                                            "contracts (offenc_bench.testing): what fails, and how to fix it.")
    parser.add_argument("name", help="an encoder, head, env or algorithm name (offenc-bench plugins lists them)")
    parser.add_argument("--set", dest="options", action="append", default=[], metavar="KEY=VALUE",
                       help="a build/make/train option (YAML value; repeatable), e.g. --set width=8")


def command(registry: PluginRegistry, args: argparse.Namespace) -> int:
    import yaml

    from offenc_bench import testing

    kinds = [kind for kind in ("encoder", "head", "env", "algorithm") if args.name in registry.entries[kind]]
    if not kinds:
        raise UsageError(unknown_name_message("plugin", args.name, sorted(
            {n for kind in ("encoder", "head", "env", "algorithm") for n in registry.names(kind)})))
    options = {}
    for item in args.options:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UsageError(f"--set {item!r}: write KEY=VALUE, e.g. --set width=8")
        options[key.strip()] = yaml.safe_load(value)
    checks = {"encoder": lambda spec: testing.check_encoder(spec, options or None),
              "head": testing.check_head,
              "env": lambda spec: testing.check_env(spec, options or None),
              "algorithm": lambda spec: testing.check_algorithm(spec, options or None)}
    failed = 0
    for kind in kinds:
        spec = registry.get(kind, args.name)
        problems = checks[kind](spec)
        failed += len(problems)
        if problems:
            console.print(f"[red]FAIL[/] {kind} {args.name}: {len(problems)} problem(s)", highlight=False)
            for problem in problems:
                console.print(f"  - {escape(problem.what)}\n    fix: {escape(problem.fix)}", highlight=False)
        else:
            console.print(f"[green]PASS[/] {kind} {args.name}: keeps the {kind} contract", highlight=False)
    return 1 if failed else 0
