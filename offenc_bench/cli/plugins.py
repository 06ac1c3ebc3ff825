"""``offenc-bench plugins``: what is installed, what failed to load and which names clash."""

from __future__ import annotations

import argparse
import json
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from offenc_bench.cli.common import console
from offenc_bench.plugins import PluginRegistry


def add_parser(commands: Any) -> None:
    """``offenc-bench plugins``'s arguments."""
    parser = commands.add_parser("plugins", help="list installed plugins",
                                  description="List every registered encoder, head, env and algorithm.")
    parser.add_argument("--json", action="store_true", help="print a JSON list instead of a table")


def command(registry: PluginRegistry, args: argparse.Namespace) -> int:
    """What is installed, what failed to load and which names clash; exit 1 when anything is broken (a
    clash stops every other command, so this one names both sides)."""
    entries = registry.all()
    if args.json:
        print(json.dumps({
            "plugins": [{"name": e.name, "kind": e.kind, "distribution": e.distribution, "version": e.version,
                         "plugin": e.plugin, "description": e.spec.description} for e in entries],
            "failed": [{"plugin": f.plugin, "distribution": f.distribution, "error": f.error}
                       for f in registry.failures],
            "conflicts": list(registry.conflicts),
        }, indent=2))
        return 1 if registry.failures or registry.conflicts else 0
    table = Table(title="offenc-bench plugins")
    for column in ("kind", "name", "description", "distribution", "version"):
        table.add_column(column)
    for e in entries:
        table.add_row(e.kind, e.name, e.spec.description, e.distribution, e.version)
    Console().print(table)
    for failure in registry.failures:
        console.print(f"[red]failed:[/] plugin {failure.plugin!r} from {failure.distribution}: "
                      f"{escape(failure.error)}", highlight=False)
    for conflict in registry.conflicts:
        console.print(f"[red]conflict:[/] {escape(conflict)}", highlight=False)
    return 1 if registry.failures or registry.conflicts else 0
