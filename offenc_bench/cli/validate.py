"""``offenc-bench validate SUITE``: check a suite and build each of its parts once, without running it."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from offenc_bench.plugins import PluginRegistry
from offenc_bench.suite.load import load_suite


def add_parser(commands: Any) -> None:
    """``offenc-bench validate``'s arguments."""
    parser = commands.add_parser("validate", help="check a suite without running it",
                                   description="Validate a suite: schema, routes, plugin names, and one "
                                               "build of the env, every encoder and every head.")
    parser.add_argument("suite", type=Path)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")


def command(registry: PluginRegistry, args: argparse.Namespace) -> int:
    from offenc_bench.run.preflight import check_suite
    from offenc_bench.suite.corpus import block_is_rendered, corpus_dirs

    suite = load_suite(args.suite, args.overrides, registry)
    found = check_suite(suite, registry)
    runs = suite.runs()
    c = suite.config
    cells = sum(not r.control for r in runs) // len(c.seeds)  # the matrix; controls are rows of their own
    left_out = len(c.encoders) * len(c.heads) - cells
    pairs = f"{len(c.encoders)} encoders x {len(c.heads)} heads"
    pairs = f"({pairs} - {left_out} excluded pairs)" if left_out else pairs
    controls = f" + {len(c.controls)} control{'s' if len(c.controls) != 1 else ''}" if c.controls else ""
    print(f"{args.suite}: valid suite {c.suite!r}: {len(runs)} runs ({pairs}{controls} x {len(c.seeds)} seeds) "
          f"on {c.env.name}, routes "
          f"{', '.join(suite.config.routes.ids)}")
    print(f"  frame {tuple(found['frame_shape'])}")
    for name, shapes in found["encoders"].items():
        print(f"  encoder {name}: " + ", ".join(f"{k} {tuple(v)}" for k, v in shapes.items()))
    for index, (corpus, folder) in enumerate(zip(suite.config.corpora, corpus_dirs(suite))):
        state = "rendered" if block_is_rendered(suite, index) else "not rendered yet: `run` renders it first"
        kind = "in-domain" if corpus.in_domain else "transfer"
        print(f"  corpus {folder}: {corpus.hours:g} h at {corpus.image_size} px from {corpus.env}, {kind} "
              f"({state})")
    for name, block in found["pretrain"].items():
        videos = f"{block['videos']} videos" if block["videos"] is not None else "the suite's corpus"
        print(f"  pretrain {name}: {block['steps']} steps at {block['image_size']} px on {block['data']} "
              f"({videos}) -> OUT/checkpoints/{block['checkpoint']}")
    return 0
