"""``offenc-bench probe-curve``: the in-domain probe against pretraining steps, for budgets from evidence.

A pretraining budget is a claim that more steps would not give the RL agent better features. The loss
curve cannot back it (a contrastive loss keeps falling while the features learn the video rather than
the road); the probe on the clips the agent will see can. A pretraining with ``snapshot_every: N``
keeps an encoder checkpoint every N steps (``<checkpoint>.step-NNNNNN.pt``, step 0 included); this
module probes each of them and the final checkpoint on one corpus (an in-domain one, for the budget)
and writes one row per step: the mean R^2 of every feature tap over the counted targets (a target the
probe predicts by its training mean scores 0, as in the leaderboard) and the feature diagnostics, to
``<checkpoint>.probe-curve.csv`` and a plot beside it.

A curve has flattened when its last steps add less than :data:`FLAT_GAIN` of mean R^2 over the last
:data:`FLAT_WINDOW` of the steps: :func:`flattened` says so, and the command prints it per tap.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from offenc_bench.plugins import PluginRegistry

#: Mean R^2 a curve may still gain over its last :data:`FLAT_WINDOW` (fraction of the steps) and count as flat.
FLAT_GAIN = 0.02
FLAT_WINDOW = 0.25
#: The CSV and plot beside a checkpoint.
CSV_SUFFIX, PNG_SUFFIX = ".probe-curve.csv", ".probe-curve.png"


def curve_points(checkpoint: Path) -> list[tuple[int, Path]]:
    """``(step, file)`` of every snapshot of ``checkpoint`` and of the checkpoint itself, by step."""
    from offenc_bench.pretrain.checkpoints import read_encoder_checkpoint
    from offenc_bench.pretrain.loop import snapshots

    final = int(read_encoder_checkpoint(checkpoint)["step"])
    points = [(step, path) for step, path in snapshots(checkpoint) if step < final]
    return points + [(final, checkpoint)]


def probe_curve(
    registry: PluginRegistry, checkpoint: Path, data: Path, clips: int = 512, image_size: int | None = None,
    frame_interval: float | None = 0.1, targets: Sequence[str] | None = None,
) -> list[dict[str, Any]]:
    """One row per step of ``checkpoint``'s pretraining: ``step``, per tap ``<tap>`` (mean R^2 over the
    counted targets) and ``<tap>.<target>`` (R^2, empty where the probe predicted the mean), and the
    diagnostics ``<tap>.between_video_share``, ``<tap>.participation_ratio``, ``<tap>.top_component_share``."""
    from offenc_bench.pretrain.checkpoints import read_encoder_checkpoint
    from offenc_bench.results.probe_values import probe_values
    from offenc_bench.run.probe.linear import load_probe_data, run_probe

    meta = read_encoder_checkpoint(checkpoint)
    spec = registry.get("encoder", meta["scheme"])
    size = image_size or int(meta["config"].get("image_size") or 0)
    if size <= 0:
        raise ValueError(f"{checkpoint}: the checkpoint does not record its image size; pass --image-size")
    probe = load_probe_data(data, clips, size, frame_interval)
    rows = []
    for step, path in curve_points(checkpoint):
        encoder = spec.build(checkpoint=str(path)).eval()
        result = run_probe(encoder, data, clips, size, probe=probe, label=f"{meta['scheme']} step {step}",
                           frame_interval=frame_interval, targets=targets)
        row: dict[str, Any] = {"step": step}
        values = probe_values(result)
        for tap in result["r2"]:
            row[tap] = values.get(tap)
            for target in (t for t in result["r2"][tap] if t != "ridge"):
                row[f"{tap}.{target}"] = values.get(f"{tap}.{target}")
            for key in ("between_video_share", "participation_ratio", "top_component_share"):
                row[f"{tap}.{key}"] = result["diagnostics"][tap][key]
        rows.append(row)
    return rows


def flattened(rows: Sequence[dict[str, Any]], tap: str) -> bool | None:
    """Whether ``tap``'s mean R^2 gained less than :data:`FLAT_GAIN` over the last :data:`FLAT_WINDOW` of
    the steps (None with fewer than three points)."""
    points = [(r["step"], r[tap]) for r in rows if r.get(tap) is not None]
    if len(points) < 3:
        return None
    last = points[-1][0]
    start = last - FLAT_WINDOW * (last - points[0][0])
    before = [v for s, v in points if s <= start]
    reference = before[-1] if before else points[0][1]
    return points[-1][1] - reference < FLAT_GAIN


def write_curve(rows: Sequence[dict[str, Any]], checkpoint: Path, title: str) -> tuple[Path, Path]:
    """The CSV and the plot (mean R^2 per tap against steps) beside ``checkpoint``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(dict.fromkeys(k for r in rows for k in r))
    out_csv = checkpoint.with_name(checkpoint.stem + CSV_SUFFIX)
    with out_csv.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=keys)
        writer.writeheader()
        writer.writerows([{k: ("" if r.get(k) is None else r[k]) for k in keys} for r in rows])
    taps = [k for k in keys if k != "step" and "." not in k]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for tap in taps:
        steps = [r["step"] for r in rows if r.get(tap) is not None]
        ax.plot(steps, [r[tap] for r in rows if r.get(tap) is not None], marker="o", label=tap)
    ax.set_xlabel("pretraining step")
    ax.set_ylabel("probe $R^2$ (mean over counted targets)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out_png = checkpoint.with_name(checkpoint.stem + PNG_SUFFIX)
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return out_csv, out_png
