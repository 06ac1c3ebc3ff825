"""``offenc-bench plan SUITE``: print :func:`offenc_bench.run.tools.plan.plan_suite`'s prediction with its basis."""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from offenc_bench.plugins import PluginRegistry
from offenc_bench.run.tools.plan import GPU_TFLOPS, Machine, bottleneck, hours, plan_suite, speed_up
from offenc_bench.suite.load import load_suite
from offenc_bench.usage import UsageError


def _machines(suite: Any, args: Any, calibration: Any) -> list[tuple[Machine, str, Any]]:
    """The machines to predict for, each with where it comes from and the compute budget it is to fit:
    the command line's (checked against the first budget), else every declared budget's, else this one."""
    for flag, value, low in (("--gpus", args.gpus, 0), ("--cpus", args.cpus, 1), ("--nodes", args.nodes, 1)):
        if value is not None and value < low:
            raise UsageError(f"{flag} {value}: must be at least {low}")
    if args.gpu_tflops is not None:
        tflops, gpu_source = args.gpu_tflops, "--gpu-tflops"
    elif calibration is not None and calibration.on_gpu:
        tflops, gpu_source = calibration.encoder_tflops, f"measured by smoke on {calibration.device}, {calibration.when}"
    else:
        tflops, gpu_source = GPU_TFLOPS, "assumed; measure it with smoke --out DIR on the GPU node, then --calibration"
    budgets = suite.config.compute_budgets
    if any(v is not None for v in (args.gpus, args.cpus, args.nodes)) or not budgets:
        first = budgets[0] if budgets else None
        gpus = args.gpus if args.gpus is not None else (first.gpus if first else 0)
        cpus = args.cpus if args.cpus is not None else (first.cpus if first else os.cpu_count() or 1)
        nodes = args.nodes if args.nodes is not None else (first.nodes if first else 1)
        source = "the command line" if budgets else "this machine"
        return [(Machine(gpus=gpus, cpus=cpus, nodes=nodes, gpu_tflops=tflops, gpu_source=gpu_source), source, first)]
    return [(Machine(gpus=b.gpus, cpus=b.cpus, nodes=b.nodes, gpu_tflops=tflops, gpu_source=gpu_source),
             "the suite's compute_budget", b) for b in budgets]


def speed_up_text(plan: Any, budget_s: float) -> str:
    """What to make faster for ``plan`` to fit ``budget_s``, with numbers: the parts that alone could do
    it, with the factor each needs (a run part also in ms per env step), else the most a part can give."""
    options = speed_up(plan, budget_s)
    able = [(lever, factor) for lever, factor, _ in options if factor is not None]
    if not able:
        best = min(options, key=lambda item: item[2]) if options else None
        return ("no single part can: " + (f"with the {best[0]} free it would still take {hours(best[2])}"
                                          if best else "nothing shortens it"))
    texts = []
    for lever, factor in able[:3]:
        text = f"the {lever} {factor:.1f}x faster"
        per_step = {"env": "env_s", "encoder": "encoder_s", "update": "update_s"}.get(lever)
        if per_step is not None and plan.runs:
            steps = sum(r.steps for r in plan.runs) or 1
            now = sum(getattr(r.cost, per_step) * r.steps for r in plan.runs) / steps
            text += f" ({now * 1e3:.2f} -> {now / factor * 1e3:.2f} ms per env step)"
        texts.append(text)
    return "make " + ", or ".join(texts)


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
    calibration = None
    if getattr(args, "calibration", None) is not None:
        from offenc_bench.run.tools.calibration import CalibrationError, read_calibration

        try:
            calibration = read_calibration(args.calibration)
        except CalibrationError as err:
            raise UsageError(f"--calibration: {err}") from None
    load = recent_load()  # before our own timing adds to it
    busy = None if load is None else busy_warning(load, usable_cores())
    out = Console(width=max(Console().width, 140))
    if busy is not None:
        out.print(f"[yellow]{busy}[/]", highlight=False)
    if calibration is not None:
        from offenc_bench.run.tools.calibration import describe

        facts = describe(calibration)
        out.print(f"calibration {args.calibration}: encoder {facts['encoder']}; video {facts['codec']}; "
                  f"{facts['measured']}", highlight=False)
    measurer = None
    for machine, source, budget in _machines(suite, args, calibration):
        plan = plan_suite(suite, registry, machine, cpus=args.cpus_per_run, gpus=args.gpus_per_run, console=console,
                          calibration=calibration, measurer=measurer)
        measurer = plan.measurer  # the next machine reuses what was timed here
        _print_plan(out, args, suite, plan, machine, source, budget)
    return 0


def _print_plan(out: Console, args: Any, suite: Any, plan: Any, machine: Machine, source: str, budget: Any) -> None:
    gpu_text = (f"{machine.gpus} GPU(s) at {machine.gpu_tflops:.3g} TFLOP/s each ({machine.gpu_source})"
                if machine.gpus else "no GPU")
    resources = plan.runs[0].resources if plan.runs else None
    out.print(f"\nplan: {args.suite} on {machine.nodes} node(s) x {machine.cpus} CPUs, {gpu_text} ({source})",
              highlight=False)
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
    out.print(f"measured here: env steps timed; encoder FLOPs counted; encoder and update on {basis}; "
              + "; ".join(f"{k} {v}" for k, v in plan.measured_here.items()), highlight=False)
    assumed = [f"GPU rate {machine.gpu_tflops:.3g} TFLOP/s ({machine.gpu_source})"] if machine.gpus else []
    assumed.append("env steps run at this machine's per-core speed on the target")
    out.print("assumed: " + "; ".join(assumed), highlight=False)
    if budget is not None:
        fits = plan.seconds <= budget.hours * 3600
        colour = "green" if fits else "red"
        where = ("" if source == "the suite's compute_budget" else
                 f", declared for {budget.nodes} x {budget.cpus} CPUs, {budget.gpus} GPUs; predicted here for "
                 f"the machine above")
        advice = "" if fits else f"; to fit, {speed_up_text(plan, budget.hours * 3600)}"
        out.print(f"[{colour}]compute budget: {budget.hours:g} h on {budget.nodes} x {budget.cpus} CPUs, "
                  f"{budget.gpus} GPUs: {'fits' if fits else 'does not fit'}[/] (predicted "
                  f"{hours(plan.seconds)}{where}{advice})", highlight=False)


def add_parser(commands: Any) -> None:
    """``offenc-bench plan``'s arguments."""
    parser = commands.add_parser("plan", help="the runs, pretrainings and resources of a suite, and its predicted "
                                            "wall time on given resources",
                               description="Time each distinct env and encoder here, then predict the suite's "
                                           "wall time on --gpus/--cpus/--nodes (default: the suite's "
                                           "compute_budget, else this machine).")
    parser.add_argument("suite", type=Path)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--gpus", type=int, default=None, help="GPUs per node")
    parser.add_argument("--cpus", type=int, default=None, help="CPU cores per node")
    parser.add_argument("--nodes", type=int, default=None, help="nodes")
    parser.add_argument("--cpus-per-run", type=float, default=None, metavar="C",
                      help="overrides the suite's resources.cpus")
    parser.add_argument("--gpus-per-run", type=float, default=None, metavar="G",
                      help="overrides the suite's resources.gpus")
    parser.add_argument("--gpu-tflops", type=float, default=None,
                      help="effective TFLOP/s of one GPU (default: --calibration's, else "
                           "offenc_bench.run.tools.plan.GPU_TFLOPS, an assumption)")
    parser.add_argument("--calibration", type=Path, default=None, metavar="FILE",
                      help="calibration.json that `smoke --out DIR` wrote on the machine to plan for: its measured "
                           "GPU rate and video codec cost replace the assumed ones")


def command(registry: PluginRegistry, args: Any) -> int:
    """Print the suite's plan: its runs, resources and predicted wall time on each machine."""
    from offenc_bench.cli.common import console

    return plan_command(registry, args, console)
