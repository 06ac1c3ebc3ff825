"""``offenc-bench probe-curve CHECKPOINT --data DIR``: the linear probe of every pretraining snapshot."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from offenc_bench.plugins import PluginRegistry
from offenc_bench.run.probe.curve import FLAT_GAIN, FLAT_WINDOW, flattened, probe_curve, write_curve


def add_parser(commands: Any) -> None:
    """``offenc-bench probe-curve``'s arguments."""
    parser = commands.add_parser(
        "probe-curve", help="the linear probe of every pretraining snapshot of a checkpoint (budget evidence)",
        description="Probe each snapshot a pretraining with `snapshot_every` kept (<checkpoint>.step-NNNNNN.pt) "
                    "and the final checkpoint on one labelled corpus (an in-domain one for a pretraining "
                    "budget), and write <checkpoint>.probe-curve.csv and .png: mean R^2 per tap against steps, "
                    "with the feature diagnostics; says whether the curve has flattened.")
    parser.add_argument("checkpoint", type=Path, help="encoder checkpoint (.pt) whose pretraining kept snapshots")
    parser.add_argument("--data", type=Path, required=True, help="labelled corpus to probe on (make-videos / a suite's corpus)")
    parser.add_argument("--clips", type=int, default=512, help="training clips of the probe (default 512)")
    parser.add_argument("--image-size", type=int, default=None, help="clip size in px (default: the checkpoint's)")
    parser.add_argument("--frame-interval", type=float, default=0.1,
                       help="seconds between a clip's frames (default 0.1: the envs' step)")
    parser.add_argument("--targets", nargs="+", default=None,
                       help="the targets the mean R^2 counts (default all of them)")


def command(registry: PluginRegistry, args: Any) -> int:
    """``offenc-bench probe-curve CHECKPOINT --data DIR``: probe every snapshot, write the curve, print it."""
    rows = probe_curve(registry, args.checkpoint, args.data, args.clips, args.image_size, args.frame_interval,
                       args.targets)
    out_csv, out_png = write_curve(rows, args.checkpoint, f"{args.checkpoint.name} on {args.data.name}")
    taps = [k for k in rows[-1] if k != "step" and "." not in k]
    for row in rows:
        print(f"step {row['step']:>7}: " + ", ".join(
            f"{tap} R^2 {row[tap]:.3f} (between-video {row[f'{tap}.between_video_share']:.0%}, "
            f"PR {row[f'{tap}.participation_ratio']:.1f})" for tap in taps if row.get(tap) is not None))
    for tap in taps:
        flat = flattened(rows, tap)
        if flat is None:
            print(f"{tap}: {len(rows)} point(s), too few to say whether the curve has flattened (keep snapshots "
                  "with snapshot_every)")
            continue
        print(f"{tap}: {'flattened' if flat else 'still rising'} (gain over the last {FLAT_WINDOW:.0%} of the "
              f"steps {'<' if flat else '>='} {FLAT_GAIN:g} R^2)")
    print(f"wrote {out_csv} and {out_png}")
    return 0
