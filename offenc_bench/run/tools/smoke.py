"""``offenc-bench smoke``: every stage of the harness once, at a tiny size, on one device.

The first command on a new machine (a GPU node above all): it renders a corpus, pretrains each built-in
scheme, computes the probe's reference rows, trains a frozen run of every pretrained encoder and an
end-to-end run, evaluates them, probes them and builds the report, each stage timed and printed with the
device it ran on. Exit 0 only when every stage passed; a stage that fails prints its error in one line and
the stages that need it are skipped. Sizes are tiny (32 px, width 8, a few steps), so it says whether
the code runs on the device, not how fast or how well. Its last stage measures what ``plan`` needs to
predict this machine's times (:mod:`offenc_bench.run.tools.calibration`): the encoder's FLOP rate on the device
at the paper's size and the video codec's cost, kept as ``calibration.json`` with ``--out``.
"""

from __future__ import annotations

import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from offenc_bench.console import log_console
from offenc_bench.plugins import PluginRegistry

#: The schemes smoke pretrains: every built-in scheme with its own objective.
SCHEMES = ("moco", "byol", "dpc", "vae", "yolopv2", "oracle")

#: The suite smoke runs (paths relative to its folder). The bullet env is the boards' and paper.yaml's.
SUITE = """\
suite: smoke
description: every stage once at a tiny size (offenc-bench smoke)
routes: {{file: routes_training.xml, ids: ["31"]}}
env: {{name: bullet, options: {{image_size: 32}}}}
episode: {{max_steps: 20}}
corpus: {{dir: corpus, hours: 0.004, image_size: 32, video_seconds: 5, env: bullet}}
encoders:
  - {{name: random, options: {{width: 8}}}}
  - {{name: e2e, options: {{width: 8}}}}
{pretrained}
heads: [avg1d_s]
controls: [{{encoder: state, head: fc_s}}]
probe: {{data: corpus, clips: 16, supervised_steps: 3}}
algorithm: {{name: ppo, options: {{num_steps_per_env: 8, tensorboard: false}}}}
seeds: [0]
num_envs: 2
budget: {{env_steps: 32}}
evaluation: {{max_steps: 5}}
"""
PRETRAINED = "  - {{name: {name}, options: {{width: 8}}, pretrain: {{data: corpus, steps: 2, batch_size: 4, num_workers: 0}}}}"


@dataclass
class Stage:
    """One line of smoke's table."""

    name: str
    device: str
    seconds: float | None
    status: str  # "ok", "FAILED: ..." or "skipped: ..."

    @property
    def passed(self) -> bool:
        return self.status == "ok"


def device_name(device: str) -> str:
    """``device`` as the table shows it: ``cpu``, or ``cuda:0 (NVIDIA H100 ...)``."""
    resolved = torch.device(device)
    if resolved.type == "cuda":
        index = resolved.index if resolved.index is not None else torch.cuda.current_device()
        return f"cuda:{index} ({torch.cuda.get_device_name(index)})"
    return str(resolved)


def suite_text(schemes: tuple[str, ...] = SCHEMES) -> str:
    """The smoke suite's YAML with one pretrained entry per scheme."""
    return SUITE.format(pretrained="\n".join(PRETRAINED.format(name=name) for name in schemes))


def smoke(registry: PluginRegistry, device: str, out: Path | None = None,
          console: Console | None = None) -> list[Stage]:
    """Run every stage into ``out`` (a temporary folder when None, removed afterwards) on ``device``;
    the stages in order, each with its device, time and outcome."""
    console = console or log_console()
    if out is None:
        with tempfile.TemporaryDirectory(prefix="offenc-bench-smoke-") as scratch:
            return _smoke(registry, device, Path(scratch), console)
    return _smoke(registry, device, Path(out), console)


def _smoke(registry: PluginRegistry, device: str, out: Path, console: Console) -> list[Stage]:
    from offenc_bench.report.build import build_report
    from offenc_bench.run.identity import run_dir, run_id
    from offenc_bench.run.pretraining import plan_suite_pretraining, resolve_checkpoints
    from offenc_bench.run.probe.cached import prepare_probe_references
    from offenc_bench.run.single_run import execute_run
    from offenc_bench.suite.corpus import ensure_corpus
    from offenc_bench.suite.load import load_suite

    out.mkdir(parents=True, exist_ok=True)
    schemes = tuple(name for name in SCHEMES if name in registry.names("encoder"))
    (out / "smoke.yaml").write_text(suite_text(schemes), encoding="utf-8")
    suite = load_suite(out / "smoke.yaml", registry=registry)
    shown = device_name(device)
    stages: list[Stage] = []

    def stage(name: str, work: Callable[[], Any], needs: list[str] = ()) -> bool:
        missing = [n for n in needs if not any(s.name == n and s.passed for s in stages)]
        if missing:
            stages.append(Stage(name, shown, None, f"skipped: needs {', '.join(missing)}"))
        else:
            console.print(f"smoke: {name} on {shown}", highlight=False)
            start = time.perf_counter()
            try:
                work()
                status = "ok"
            except Exception as error:  # noqa: BLE001 - every failure is one table line, the rest goes on
                status = f"FAILED: {type(error).__name__}: {' '.join(str(error).split())[:200]}"
                console.print(f"[red]smoke: {escape(name)} failed[/]\n{escape(traceback.format_exc())}",
                              highlight=False)
            stages.append(Stage(name, shown, time.perf_counter() - start, status))
        return stages[-1].passed

    stage("corpus render", lambda: ensure_corpus(suite, console, progress=False))
    prepared: dict[str, Any] = {}

    def plan() -> None:
        prepared["plans"] = plan_suite_pretraining(suite, registry, device)
        prepared["runs"], prepared["jobs"] = resolve_checkpoints(suite, registry, out, device, prepared["plans"])

    stage("pretraining plan", plan, ["corpus render"])
    from offenc_bench.pretrain.plan import run_plan

    for job in prepared.get("jobs", []):
        stage(f"pretrain {job.plan.spec.name}",
              lambda job=job: run_plan(job.plan, job.path, console=console, progress=False), ["pretraining plan"])
    runs = prepared.get("runs", [])
    probed = next((r for r in runs if r.probe is not None and not r.control), None)
    if probed is not None:
        stage("probe references", lambda: prepare_probe_references(probed, registry, out, device=device),
              ["pretraining plan"])
    finished = []
    for spec in runs:
        trained_by_rl = registry.get("encoder", spec.encoder.name).trainable
        kind = "control" if spec.control else "end-to-end" if trained_by_rl else "frozen"
        needs = ["probe references"] + ([f"pretrain {spec.encoder.name}"] if spec.checkpoint_id else [])
        if spec.control:
            needs = ["pretraining plan"]
        if stage(f"{kind} RL {spec.encoder.name}/{spec.head.name} (train, evaluate, probe)",
                 lambda spec=spec: execute_run(spec, registry, out, device=device), needs):
            finished.append(run_dir(out, spec))
            console.print(f"smoke: {run_id(spec)} done", highlight=False)
    if finished:
        stage("report", lambda: build_report(finished, out / "report"))
    from offenc_bench.run.tools.calibration import CALIBRATION_FILE, calibrate

    # the rates plan reads (plan SUITE --calibration DIR/calibration.json): measured, not assumed
    stage("calibration (encoder rate, video codec)", lambda: calibrate(device, shown).write(out / CALIBRATION_FILE))
    return stages


def stage_table(stages: list[Stage]) -> Table:
    """The table smoke prints at the end."""
    table = Table(title="offenc-bench smoke")
    for column, justify in (("stage", "left"), ("device", "left"), ("seconds", "right"), ("result", "left")):
        table.add_column(column, justify=justify)
    for s in stages:
        colour = "green" if s.passed else "yellow" if s.status.startswith("skipped") else "red"
        table.add_row(escape(s.name), escape(s.device), "" if s.seconds is None else f"{s.seconds:.1f}",
                      f"[{colour}]{escape(s.status)}[/]")
    return table
