"""``offenc-bench run SUITE``: every pretraining and run of a suite (locally, as shards or as Ray tasks), then its report."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rich.markup import escape

from offenc_bench.cli.common import console
from offenc_bench.plugins import PluginRegistry
from offenc_bench.suite.load import load_suite
from offenc_bench.usage import UsageError


def add_parser(commands: Any) -> None:
    """``offenc-bench run``'s arguments."""
    parser = commands.add_parser("run", help="run a suite: train every encoder x head x seed, write results",
                              description="Run every entry of a suite; finished runs are skipped.")
    parser.add_argument("suite", type=Path, help="suite YAML file, e.g. suites/quick.yaml")
    parser.add_argument("--out", type=Path, default=Path("runs"), help="results directory (default: runs)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                     help="override a suite field, e.g. --set budget.episodes=20 (YAML value; repeatable)")
    parser.add_argument("--device", default="auto",
                     help="torch device for the encoder, heads and PPO: auto (default: cuda when there is a GPU, "
                          "else cpu), cpu, cuda, cuda:1, ...")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: all cores)")
    parser.add_argument("--shard", default=None, metavar="I/N",
                     help="run only the I-th of N round-robin slices of the suite (e.g. a SLURM array task); "
                          "`report` merges the shard folders and refuses gaps and overlaps")
    parser.add_argument("--executor", choices=("local", "ray"), default="local",
                     help="local (default): one run after another in this process; ray: every pretraining "
                          "and run a Ray task (pip install -e '.[ray]')")
    parser.add_argument("--address", default=None,
                     help="Ray cluster address (e.g. ray://head:10001 or auto); default: start Ray on this machine")
    parser.add_argument("--max-parallel", type=int, default=None, metavar="N",
                     help="Ray: at most N runs at once (default: as many as the cluster's resources allow)")
    parser.add_argument("--cpus-per-run", type=float, default=None, metavar="C",
                     help="CPUs per run and per pretraining (overrides the suite's resources.cpus; default 1)")
    parser.add_argument("--gpus-per-run", type=float, default=None, metavar="G",
                     help="GPUs per run, fractions allowed (overrides the suite's resources.gpus; default 0)")
    parser.add_argument("--ray-results", choices=("shared", "driver"), default="shared",
                     help="Ray: shared (default): workers write into --out, which every node can reach; "
                          "driver: workers send their files back and this process writes them")
    parser.add_argument("--num-cpus", type=int, default=None, metavar="N",
                     help="Ray started here (no --address): the CPUs it may use (default: all of this machine's)")
    parser.add_argument("--max-retries", type=int, default=2, metavar="N",
                     help="Ray: retries of a task whose worker died (default 2)")


def command(registry: PluginRegistry, args: argparse.Namespace) -> int:
    import torch

    from offenc_bench.results.shards import parse_shard
    from offenc_bench.run.execution.ray_executor import RayClusterError, RayUnavailableError
    from offenc_bench.run.execution.suite_runner import RunsFailedError, RunStoppedError, run_suite

    try:
        shard = parse_shard(args.shard) if args.shard is not None else None
    except ValueError as err:
        raise UsageError(str(err)) from None
    from offenc_bench.pretrain.config import OptionError
    from offenc_bench.pretrain.loop import resolve_device

    try:
        device = str(resolve_device(args.device))
    except OptionError as err:
        raise UsageError(f"--device {args.device}: {err}") from None
    if args.executor == "ray":  # a cluster's workers do not start in this directory: every path absolute
        args.suite, args.out = args.suite.resolve(), args.out.resolve()
    suite = load_suite(args.suite, args.overrides, registry)
    ray = None
    if args.executor == "ray":
        from offenc_bench.run.execution.ray_executor import RayOptions

        if args.max_parallel is not None and args.max_parallel < 1:
            raise UsageError(f"--max-parallel {args.max_parallel}: must be at least 1")
        if args.max_retries < 0:
            raise UsageError(f"--max-retries {args.max_retries}: must be 0 or more")
        if args.num_cpus is not None and args.num_cpus < 1:
            raise UsageError(f"--num-cpus {args.num_cpus}: must be at least 1")
        if args.address is not None and args.num_cpus is not None:
            raise UsageError("--num-cpus sizes a Ray started here; with --address the cluster has its own CPUs")
        if args.gpus_per_run is not None and args.gpus_per_run < 0:
            raise UsageError(f"--gpus-per-run {args.gpus_per_run}: must be 0 or more")
        ray = RayOptions(address=args.address, max_parallel=args.max_parallel, cpus=args.cpus_per_run,
                         gpus=args.gpus_per_run, results=args.ray_results, max_retries=args.max_retries,
                         num_cpus=args.num_cpus)
        device = args.device  # resolved by each worker: `auto` is cuda only where the task holds a GPU
    elif (any(v is not None for v in (args.address, args.max_parallel, args.gpus_per_run, args.num_cpus))
          or args.ray_results != "shared"):
        raise UsageError("--address, --max-parallel, --gpus-per-run, --num-cpus and --ray-results need "
                         "--executor ray")
    if args.cpus_per_run is not None and args.cpus_per_run <= 0:
        raise UsageError(f"--cpus-per-run {args.cpus_per_run}: must be more than 0")
    threads = args.threads or (max(1, int(args.cpus_per_run)) if args.cpus_per_run else None)
    if threads and ray is None:
        torch.set_num_threads(threads)
    from offenc_bench.data.clips import NoUsableVideoError, worker_error_message

    try:
        run_suite(suite, registry, args.out, device=device, console=console, shard=shard, ray=ray,
                  threads=threads)
    except RayUnavailableError as err:
        raise UsageError(str(err)) from None
    except NoUsableVideoError as err:  # frames that scanned fine failed while pretraining
        raise UsageError(f"{args.suite}: pretraining data: {worker_error_message(err)}") from None
    except (RunsFailedError, RunStoppedError, RayClusterError) as err:
        console.print(f"[red]error:[/] {escape(str(err))}", highlight=False)
        return 1
    return 0
