"""``offenc-bench smoke``: every stage once at a tiny size on a device."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

from rich.console import Console

from offenc_bench.cli.common import console
from offenc_bench.plugins import PluginRegistry
from offenc_bench.usage import UsageError


def add_parser(commands: Any) -> None:
    """``offenc-bench smoke``'s arguments."""
    parser = commands.add_parser(
        "smoke", help="every stage once at a tiny size on a device: the first command on a new machine",
        description="Render a tiny corpus, pretrain every built-in scheme, compute the probe's references, "
                    "train, evaluate and probe a frozen run of each encoder, an end-to-end run and the state "
                    "control, and build the report, all at 32 px and width 8 on --device; each stage is "
                    "printed with its device and time. Exit 0 when every stage passed, 1 otherwise.")
    parser.add_argument("--device", default="auto", help="torch device: auto (cuda when available, else cpu), "
                       "cpu, cuda, cuda:1, ... (default: auto)")
    parser.add_argument("--out", type=Path, default=None, help="keep the stages' files (and smoke.json, the "
                       "table as data) here (default: a temporary folder, removed afterwards)")


def command(registry: PluginRegistry, args: argparse.Namespace) -> int:

    import torch

    from offenc_bench.pretrain.loop import resolve_device
    from offenc_bench.run.identity import write_atomic
    from offenc_bench.run.tools.smoke import smoke, stage_table

    try:
        device = str(resolve_device(args.device))
    except ValueError as err:
        raise UsageError(f"--device {args.device}: {err}") from None
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError(f"--device {args.device}: torch sees no CUDA device here (torch {torch.__version__})")
    stages = smoke(registry, device, args.out, console)
    Console(width=max(Console().width, 120)).print(stage_table(stages))
    if args.out is not None:
        write_atomic(args.out / "smoke.json", json.dumps([dataclasses.asdict(s) for s in stages], indent=2) + "\n")
    failed = [s for s in stages if not s.passed]
    verdict = "[green]smoke: PASS[/]" if not failed else f"[red]smoke: FAIL[/] ({len(failed)} of {len(stages)} stages)"
    console.print(f"{verdict} on {stages[0].device if stages else device}", highlight=False)
    return 0 if not failed else 1
