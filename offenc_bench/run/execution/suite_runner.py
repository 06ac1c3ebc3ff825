"""Run a whole suite: validate, then each run in turn (skipping finished ones), then the leaderboard."""

from __future__ import annotations

import contextlib
import time
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from offenc_bench.console import LogTicker, log_console
from offenc_bench.contracts import EpisodeRecord
from offenc_bench.locking import held_alone
from offenc_bench.plugins import PluginRegistry
from offenc_bench.results.document import load_result, process_commit
from offenc_bench.results.shards import shard_slice, write_shard_file
from offenc_bench.rl.env_worker import EnvWorkerDied
from offenc_bench.run.execution.resources import torch_threads
from offenc_bench.run.identity import MANIFEST_FILE, is_finished, run_dir, run_id, write_atomic
from offenc_bench.run.preflight import check_suite
from offenc_bench.run.pretraining import plan_suite_pretraining, prepare_checkpoints
from offenc_bench.run.single_run import execute_run
from offenc_bench.suite.corpus import ensure_corpus
from offenc_bench.suite.runs import RunSpec, Suite

if TYPE_CHECKING:
    from offenc_bench.run.execution.ray_executor import RayOptions

LEADERBOARD_FILE = "leaderboard.md"
#: Where ``run`` writes the full report (what ``offenc-bench report`` makes of the suite's runs).
REPORT_DIR = "report"


def _progress(console: Console) -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[unit]}"),
        TextColumn("mean reward (last 10) {task.fields[reward]}"),
        TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
    )


def _train_with_progress(progress: Progress, label: str, spec: RunSpec, registry: PluginRegistry,
                         out: Path, device: str) -> dict:
    by_episodes = spec.budget.episodes is not None
    total = spec.budget.episodes if by_episodes else spec.budget.env_steps
    task = progress.add_task(label, total=total, unit="episodes" if by_episodes else "env steps", reward="-",
                             rate="")
    recent: deque[float] = deque(maxlen=10)
    started, steps, episodes = time.perf_counter(), 0, 0
    tick = LogTicker(progress.console)

    def on_episode(episode: EpisodeRecord) -> None:
        nonlocal steps, episodes
        recent.append(episode.reward)
        steps += episode.steps  # env steps of finished episodes: the loop's rate, however long episodes are
        episodes += 1
        rate = steps / max(time.perf_counter() - started, 1e-9)
        reward = f"{sum(recent) / len(recent):.2f}"
        progress.update(task, advance=1 if by_episodes else episode.steps, reward=reward,
                        rate=f"{rate:.0f} env steps/s")
        done = episodes if by_episodes else steps
        tick(f"{label}: {done:,}/{total:,} {'episodes' if by_episodes else 'env steps'}, mean reward (last 10) "
             f"{reward}, {rate:.0f} env steps/s")

    result = execute_run(spec, registry, out, on_episode=on_episode, device=device)
    progress.update(task, completed=total)
    return result


class RunsFailedError(RuntimeError):
    """Some runs of a suite failed (under Ray, where the others finish); the message lists them."""

    def __init__(self, failures: list) -> None:
        self.failures = failures
        lines = "\n".join(f"  {f.run_id}: {f.error}" for f in failures)
        super().__init__(f"{len(failures)} run(s) failed; the others finished and are in the table:\n{lines}\n"
                         "fix the cause and rerun the same command: finished runs are skipped")


class RunStoppedError(RuntimeError):
    """A run stopped by a fault outside it (its env worker killed): the message names the run, its env and
    that the same command resumes it."""


def run_suite(suite: Suite, registry: PluginRegistry, out: Path, device: str = "cpu",
              console: Console | None = None, shard: tuple[int, int] | None = None,
              ray: RayOptions | None = None, threads: int | None = None, report: bool = True) -> list[dict]:
    """Run every entry of ``suite`` into ``out``; returns the result documents (finished ones reread).

    Finished runs (their ``result.json`` exists) are skipped, so an interrupted suite resumes where it
    stopped. A ``corpus:`` block is rendered first unless it exists. Encoders with a ``pretrain`` block
    are pretrained next into ``out/checkpoints`` unless cached there (see
    :func:`~offenc_bench.run.pretraining.prepare_checkpoints`). At the end the leaderboard is printed and
    written to ``out/leaderboard.md``, the run ids to ``out/<suite>/runs.txt`` and the report of these
    runs (not of older runs left in the folder) to ``out/report``. With ``shard=(I, N)`` only the I-th of
    N round-robin slices of the runs is run (:mod:`offenc_bench.results.shards`), with the checkpoints it needs,
    and ``out/<suite>/shard-I-of-N.json`` replaces ``runs.txt``. With ``ray`` every pretraining and run
    is a Ray task (:mod:`offenc_bench.run.execution.ray_executor`); runs that fail there are reported and raise
    :class:`RunsFailedError` after the others have finished and the table is written. ``threads`` is
    what ``--threads`` set (the caller set it); without it the suite's ``resources.cpus`` sets torch's
    threads for the local executor. ``report=False`` leaves the report and its table out (``verify`` reads
    the results themselves).
    """
    console = console or log_console()
    process_commit()  # pin the commit now: a long suite's results name the code it started with
    name = suite.config.suite
    job = f"{name}.run" if shard is None else f"{name}.run-shard-{shard[0]}-of-{shard[1]}"
    with contextlib.ExitStack() as stack:
        # one process per suite (or shard) and --out: a second would redo and overwrite the first's runs.
        # The lock (OUT/.<suite>.run.lock) sits beside the suite's folder, not among its run folders.
        stack.enter_context(held_alone(
            Path(out) / job, f"{Path(out) / name} ({'the whole suite' if shard is None else f'shard {shard[0]}/{shard[1]}'})",
            "wait for it to finish (a rerun then resumes), or give this one another --out"))
        if ray is None:
            ensure_corpus(suite, console)  # before planning: the pretrain and probe blocks read it
        else:  # one Ray for the corpus's videos (parallel tasks) and then the runs
            from offenc_bench.run.execution.ray_executor import ray_session

            session = stack.enter_context(ray_session(ray))
            ensure_corpus(suite, console, render_many=session.render_videos, render_parallel=session.parallel)
        return _run_planned(suite, registry, out, device, console, shard, ray, threads, report)


def _run_planned(suite: Suite, registry: PluginRegistry, out: Path, device: str, console: Console,
                 shard: tuple[int, int] | None, ray: RayOptions | None, threads: int | None,
                 report: bool = True) -> list[dict]:
    """:func:`run_suite` once the corpus is there: plan the pretrainings, run, write the table."""
    plans = plan_suite_pretraining(suite, registry, device)
    check_suite(suite, registry, plans)
    positions = None
    total = len(suite.runs())
    if shard is not None:
        positions = set(range(total)[shard[0] - 1 :: shard[1]])
        console.print(f"shard {shard[0]}/{shard[1]}: {len(positions)} of the suite's {total} runs",
                      highlight=False)
    failures = []
    if ray is None:
        runs, results = _run_local(suite, registry, out, device, console, plans, positions, shard, threads)
    else:
        from offenc_bench.run.execution.ray_executor import run_on_ray

        runs, results, failures = run_on_ray(suite, registry, out, plans, device, console, ray, positions)
    _finish(suite, out, runs, console, shard, total, report)
    if failures:
        raise RunsFailedError(failures)
    return results


def _run_local(suite: Suite, registry: PluginRegistry, out: Path, device: str, console: Console,
               plans: dict, positions: set[int] | None, shard: tuple[int, int] | None,
               threads: int | None) -> tuple[list[RunSpec], list[dict]]:
    """The embedded executor: pretrainings, then each run in turn, in this process."""
    import torch

    declared = suite.config.resources if threads is None else None
    if declared is not None:  # a pretraining's declared CPUs, as a Ray task of it gets (the same float path)
        torch.set_num_threads(torch_threads(declared.for_pretraining()))
    runs = prepare_checkpoints(suite, registry, out, device=device, console=console, plans=plans,
                               positions=positions)
    if shard is not None:
        runs = shard_slice(runs, *shard)
    if declared is not None:  # the run's declared CPUs
        torch.set_num_threads(torch_threads(declared))
    results = []
    with _progress(console) as progress:
        for index, spec in enumerate(runs, start=1):
            directory = run_dir(out, spec)
            label = f"[{index}/{len(runs)}] {run_id(spec)}"
            if is_finished(directory):
                progress.console.print(f"{label}: finished earlier, skipped ({directory})")
                results.append(load_result(directory))
                continue
            try:
                results.append(_train_with_progress(progress, label, spec, registry, out, device))
            except EnvWorkerDied as err:
                raise RunStoppedError(
                    f"{label} (env {spec.env.name!r}): {err}; rerun the same command: "
                    "finished runs are kept and this run resumes from its last saved state") from err
    return runs, results


#: The report's columns `run` prints in the terminal, by title (every column is in OUT/leaderboard.md), and
#: by title prefix for those whose title carries the confidence level or the tap.
TERMINAL_COLUMNS = ("suite", "encoder", "head", "seeds", "reward (first)", "reward", "steps", "collisions", "vs")
TERMINAL_PREFIXES = ("AUC", "P(> vs)", "driving score", "probe R^2", "flag")


def _finish(suite: Suite, out: Path, runs: list[RunSpec], console: Console,
            shard: tuple[int, int] | None, total: int, report: bool = True) -> None:
    """The run list or shard file, then the report of these runs (``out/report``), its table printed and
    copied to ``out/leaderboard.md``: one table, one set of rules."""
    if shard is None:
        write_atomic(out / suite.config.suite / MANIFEST_FILE, "".join(f"{run_id(spec)}\n" for spec in runs))
    else:
        write_shard_file(out / suite.config.suite, suite.config.suite, *shard, [run_id(s) for s in runs], total)
    console.print(f"results in {out / suite.config.suite}", highlight=False)
    finished = [run_dir(out, spec) for spec in runs if is_finished(run_dir(out, spec))]
    if finished and report:
        _write_report(suite, out, finished, console)


def _write_report(suite: Suite, out: Path, directories: list[Path], console: Console) -> None:
    """The full report (tables with CIs, figures, index.html) of this suite's runs into ``OUT/report``;
    its table is printed and written to ``OUT/leaderboard.md``."""
    from offenc_bench.report.build import ReportError, build_report

    try:
        report = build_report(directories, out / REPORT_DIR)
    except ReportError as err:  # e.g. a plugin's result the report cannot read
        console.print(f"no report written: {escape(str(err))}; build one with `offenc-bench report`", highlight=False)
        return
    shown = [c for c in report.columns if c.title in TERMINAL_COLUMNS or c.title.startswith(TERMINAL_PREFIXES)]
    table = Table(title=f"offenc-bench leaderboard: {suite.config.suite}",
                  caption=f"all columns and the rules: {out / LEADERBOARD_FILE}")
    for column in shown:
        table.add_column(column.title, justify="right" if column.numeric else "left")
    for row in report.rows:
        table.add_row(*(escape(column.cell(row)) for column in shown))
    # Piped output gets rich's 80 columns, which truncates every cell: give the table the room it needs.
    stdout = Console()
    if not stdout.is_terminal:
        stdout = Console(width=max(stdout.width, 160))
    stdout.print(table)
    write_atomic(out / LEADERBOARD_FILE, (report.out / LEADERBOARD_FILE).read_text())
    for warning in report.warnings:
        console.print(f"[red]warning:[/] {escape(warning)}", highlight=False)
    for verdict in report.verdicts:
        colour = {True: "green", False: "red", None: "yellow"}[verdict.valid]
        console.print(f"[{colour}]board:[/] {escape(verdict.text)}", highlight=False)
    console.print(f"report: {report.out / 'index.html'} ({len(report.figures)} figures); table in "
                  f"{out / LEADERBOARD_FILE}", highlight=False)
