"""``offenc-bench pretrain --scheme S --data DIR --out FILE``: one encoder pretrained offline."""

from __future__ import annotations

import argparse
import difflib
from pathlib import Path
from typing import Any

from rich.markup import escape

from offenc_bench.cli.common import console
from offenc_bench.plugins import PluginRegistry, unknown_name_message
from offenc_bench.suite.overrides import apply_overrides, parse_overrides
from offenc_bench.usage import UsageError


def add_parser(commands: Any) -> None:
    """``offenc-bench pretrain``'s arguments."""
    parser = commands.add_parser(
        "pretrain", help="pretrain an encoder scheme on a video folder and write its checkpoint",
        description="Train an encoder offline with its scheme (moco, byol, vae, dpc, yolopv2, ...) and write "
                    "an encoder checkpoint for a suite's `checkpoint:`. Loss curves go next to it "
                    "(.losses.csv, .losses.png); an interrupted run resumes from its .state.pt.")
    parser.add_argument("--scheme", required=True, help="an encoder with a pretraining scheme, e.g. moco")
    parser.add_argument("--data", type=Path, required=True,
                          help="video folder: BDD100K layout, video files, frame folders, or a make-videos corpus")
    parser.add_argument("--out", type=Path, required=True, help="checkpoint to write, e.g. checkpoints/moco.pt")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                          help="a loop option (steps, batch_size, lr, image_size, num_workers, augment.hue, ...), "
                               "a scheme option (temperature, beta, ...) or an encoder option (width, norm, ...; "
                               "write encoder.seed for the init seed); YAML value; repeatable")
    parser.add_argument("--steps", type=int, default=None, help="optimizer steps (same as --set steps=N)")
    parser.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: all cores)")
    parser.add_argument("--restart", action="store_true",
                          help="ignore an earlier resume state and train from step 0, replacing OUT")


def pretrain_inputs(spec: Any, overrides: list[str], steps: int | None) -> tuple[dict, dict]:
    """Split ``--set`` values into encoder options and the loop + scheme settings of a pretrain block.

    Loop and scheme names go to the settings; ``encoder.KEY`` and every other name to the encoder,
    whose ``build`` rejects what it does not know.
    """
    from offenc_bench.pretrain.config import LOOP_FIELDS

    values = apply_overrides({}, parse_overrides(overrides))
    encoder = values.pop("encoder", {})
    if not isinstance(encoder, dict):
        raise UsageError("--set encoder.KEY=VALUE sets one encoder option, e.g. --set encoder.seed=1")
    settings = {}
    for key, value in values.items():
        (settings if key in LOOP_FIELDS or key in spec.pretrain.defaults else encoder)[key] = value
    if steps is not None:
        settings["steps"] = steps
    return encoder, settings


def command(registry: PluginRegistry, args: argparse.Namespace) -> int:
    import torch

    from offenc_bench.pretrain.config import LOOP_FIELDS, OptionError
    from offenc_bench.pretrain.plan import plan_pretraining, run_plan

    schemes = [n for n in registry.names("encoder") if registry.get("encoder", n).pretrain is not None]
    if args.scheme not in schemes:
        if args.scheme in registry.entries["encoder"]:
            raise UsageError(f"--scheme {args.scheme}: encoder {args.scheme!r} is not pretrained offline "
                             f"(schemes: {', '.join(schemes)})")
        raise UsageError(f"--scheme: {unknown_name_message('pretraining scheme', args.scheme, schemes)}")
    if args.threads:
        torch.set_num_threads(args.threads)
    spec = registry.get("encoder", args.scheme)
    encoder_options, settings = pretrain_inputs(spec, args.overrides, args.steps)
    try:
        plan = plan_pretraining(spec, args.data, encoder_options, settings, args.device)
    except OptionError as err:
        flag = "--data" if err.key == "data" else f"--set {err.key}" if err.key else "--set"
        raise UsageError(f"{flag}: {err}") from None
    except (ValueError, TypeError) as err:
        # A name that is neither a loop nor a scheme option went to the encoder, which refused it: it is
        # most often a misspelt loop or scheme option, so suggest the closest of those as well.
        known = [*LOOP_FIELDS, *spec.pretrain.defaults]
        bad = next((k for k in encoder_options if repr(k) in str(err)), None)
        close = difflib.get_close_matches(bad, known, n=1) if bad else []
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise UsageError(
            f"--set {bad or ''}: encoder {args.scheme!r}: {err}{hint} (loop options: {', '.join(LOOP_FIELDS)}; "
            f"{args.scheme} options: {', '.join(spec.pretrain.defaults)})"
        ) from None
    from offenc_bench.data.clips import NoUsableVideoError, worker_error_message

    try:
        out = run_plan(plan, args.out, resume=not args.restart, console=console)
    except NoUsableVideoError as err:  # frames that scanned fine failed while training (files changed)
        raise UsageError(f"--data {args.data}: {worker_error_message(err)} (steps up to the last resume "
                         "state are kept; rerun to resume)") from None
    except FloatingPointError as err:
        console.print(f"[red]error:[/] {escape(str(err))}", highlight=False)
        return 1
    summary = torch.load(out, map_location="cpu", weights_only=True).get("summary", {})
    print(f"{out}: {args.scheme} encoder, {plan.config.steps} steps; loss {summary.get('loss_start', float('nan')):.4g}"
          f" -> {summary.get('loss_end', float('nan')):.4g}; {summary.get('clips_per_s', float('nan')):.1f} clips/s "
          f"on {summary.get('device', '?')}")
    print(f"  curves: {out.with_name(out.stem + '.losses.csv')}, {out.with_name(out.stem + '.losses.png')}")
    return 0
