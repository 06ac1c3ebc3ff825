"""``offenc-bench plan``: print :func:`offenc_bench.run.plan.plan_suite`'s prediction with its basis."""

from __future__ import annotations

import os
from collections import defaultdict
from typing import Any

from rich.console import Console
from rich.table import Table

from offenc_bench.plugins import PluginRegistry
from offenc_bench.run.plan import GPU_TFLOPS, Machine, bottleneck, hours, plan_suite
from offenc_bench.suite.config import load_suite


def _machine(suite: Any, args: Any) -> tuple[Machine, str]:
    declared = suite.config.compute_budget
    gpus = args.gpus if args.gpus is not None else (declared.gpus if declared else 0)
    cpus = args.cpus if args.cpus is not None else (declared.cpus if declared else os.cpu_count() or 1)
    nodes = args.nodes if args.nodes is not None else (declared.nodes if declared else 1)
    tflops = args.gpu_tflops if args.gpu_tflops is not None else GPU_TFLOPS
    for flag, value, low in (("--gpus", gpus, 0), ("--cpus", cpus, 1), ("--nodes", nodes, 1)):
        if value < low:
            from offenc_bench.cli import UsageError

            raise UsageError(f"{flag} {value}: must be at least {low}")
    source = "the command line" if any(v is not None for v in (args.gpus, args.cpus, args.nodes)) else (
        "the suite's compute_budget" if declared else "this machine")
    return Machine(gpus=gpus, cpus=cpus, nodes=nodes, gpu_tflops=tflops), source


def busy_warning(load: float, cores: int) -> str | None:
    """A warning when other work keeps at least half the cores busy: ``plan`` times the env and the
    encoders here, and beside other work (worst with oversubscribed OpenMP threads) they can come out
    several times slower than the machine's idle speed."""
    if load < 0.5 * cores:
        return None
    return (f"warning: this machine is busy (1-minute load {load:.1f} on {cores} cores; a command that just "
            "ended counts too): the env and encoder "
            "timings below were taken beside other work and can be several times too slow; plan again on an "
            "idle machine before trusting the run times")


def usable_cores() -> int:
    """The cores this process may run on (its affinity, where the OS has one), not the host's count."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on every OS
        return os.cpu_count() or 1


def recent_load() -> float | None:
    """The 1-minute load average, where the OS has one."""
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return None


def plan_command(registry: PluginRegistry, args: Any, console: Console) -> int:
    suite = load_suite(args.suite, args.overrides, registry)
    machine, source = _machine(suite, args)
    load = recent_load()  # before our own timing adds to it
    busy = None if load is None else busy_warning(load, usable_cores())
    plan = plan_suite(suite, registry, machine, cpus=args.cpus_per_run, gpus=args.gpus_per_run, console=console)
    out = Console(width=max(Console().width, 140))
    gpu_text = (f"{machine.gpus} GPU(s) at {machine.gpu_tflops:g} TFLOP/s each"
                + (" (assumed, --gpu-tflops)" if args.gpu_tflops is None else "")) if machine.gpus else "no GPU"
    resources = plan.runs[0].resources if plan.runs else None
    out.print(f"plan: {args.suite} on {machine.nodes} node(s) x {machine.cpus} CPUs, {gpu_text} ({source})",
              highlight=False)
    if busy is not None:
        out.print(f"[yellow]{busy}[/]", highlight=False)
    if resources is not None:
        out.print(f"{len(plan.runs)} runs, each {resources.cpus:g} CPU(s) and {resources.gpus:g} GPU(s): "
                  f"{plan.slots} at once", highlight=False)
        if plan.slots > 1:
            out.print("(with --executor ray or shards; `run` alone does one at a time: plan it with "
                      "--cpus-per-run and --cpus equal)", highlight=False)
    for name, seconds, basis in plan.pretrainings:
        out.print(f"pretraining {name}: {hours(seconds)} ({basis})", highlight=False)
    for name, seconds, basis in plan.side_work:
        out.print(f"{name}: {hours(seconds)} ({basis})", highlight=False)

    table = Table(title="per run (seeds alike)", title_justify="left")
    for column in ("encoder", "head", "runs", "env steps", "GFLOP/clip", "env ms/step", "encoder ms/step",
                   "update ms/step", "evaluation", "run time", "slowest part"):
        table.add_column(column, justify="left" if column in ("encoder", "head", "slowest part") else "right")
    groups: dict[tuple[str, str], list] = defaultdict(list)
    for run in plan.runs:
        groups[(run.spec.encoder.name, run.spec.head.name)].append(run)
    for (encoder, head), runs in groups.items():
        run = runs[0]
        parts = run.parts
        slowest = max(parts, key=parts.get)
        table.add_row(encoder, head, str(len(runs)), f"{run.steps:,}", f"{run.cost.encoder_gflop:.2f}",
                      f"{run.cost.env_s * 1e3:.2f}", f"{run.cost.encoder_s * 1e3:.2f}",
                      f"{run.cost.update_s * 1e3:.2f}", hours(parts["evaluation"]), hours(run.seconds),
                      f"{slowest} ({parts[slowest] / run.seconds:.0%})")
    out.print(table)
    part, share = bottleneck(plan)
    out.print(f"predicted wall time: {hours(plan.seconds)} (each run starts once its encoder's pretraining has "
              f"ended and its resources are free; at most {plan.slots} runs at once); the bottleneck is the {part} "
              f"({share:.0%} of all run time)", highlight=False)
    basis = plan.runs[0].cost.basis if plan.runs else ""
    out.print(f"basis: env steps timed here; encoder FLOPs counted; encoder and update on {basis}; "
              + "; ".join(f"{k} {v}" for k, v in plan.measured_here.items()), highlight=False)
    declared = suite.config.compute_budget
    if declared is not None:
        fits = plan.seconds <= declared.hours * 3600
        colour = "green" if fits else "red"
        where = ("" if source == "the suite's compute_budget" else
                 f", declared for {declared.nodes} x {declared.cpus} CPUs, {declared.gpus} GPUs; predicted here for "
                 f"the machine above")
        out.print(f"[{colour}]compute budget: {declared.hours:g} h on {declared.nodes} x {declared.cpus} CPUs, "
                  f"{declared.gpus} GPUs: {'fits' if fits else 'does not fit'}[/] (predicted "
                  f"{hours(plan.seconds)}{where}{'' if fits else f'; the {part} is what to speed up'})",
                  highlight=False)
    return 0
