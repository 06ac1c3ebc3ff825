"""The Ray executor: every pretraining and every run of a suite is a Ray task (``run --executor ray``).

The driver (the ``offenc-bench run`` process) validates the suite and renders its corpus as one-CPU
tasks, a video each (the same bytes as a render in one process: :func:`~offenc_bench.data.corpus.make_videos`),
which the driver writes into the corpus folder. It then submits one task per checkpoint still to pretrain and one per unfinished run; a run that needs a checkpoint
takes the pretraining task's result as an argument, so Ray starts it only once that checkpoint exists.
Each task asks for the suite's ``resources`` (CPUs, a share of a GPU) and sets its torch threads to its
CPUs. A task whose worker dies (killed, out of memory, node lost) is retried up to ``max_retries``
times; a task that raises is not retried (our errors are deterministic) and is reported with its error
while the other runs finish.

Where results go (``results``):

- ``"shared"`` (default): ``--out`` is on storage every worker can reach (one machine, NFS, a cluster's
  shared disk). Workers write checkpoints, probe caches and run folders there, with the same atomic
  writes as the local executor, so a retried pretraining resumes from its last state.
- ``"driver"``: ``--out`` exists only where the driver runs. Workers train into a scratch folder of
  their own node and send the run folder's files (and each pretrained checkpoint) back as bytes; the
  driver writes them into ``--out`` atomically. Checkpoints reach the runs through Ray's object store.
  A pretraining's resume states come back too (through the progress actor), so a retry on another node,
  or a later driver, resumes it from its last save.

Either way every node needs the same installation (offenc-bench and the plugins) and the suite's own
inputs (route files, corpus, named checkpoints) at the same paths. Progress comes back through a small
Ray actor that workers post to; ``ray`` is imported only here (the extra ``offenc-bench[ray]``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import os
import tempfile
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Literal

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

from offenc_bench.plugins import PluginRegistry
from offenc_bench.pretrain.plan import PretrainPlan
from offenc_bench.results.atomic import write_bytes_atomic
from offenc_bench.results.document import load_result, process_commit
from offenc_bench.run.execution.resources import run_resources, torch_threads
from offenc_bench.run.identity import RESULT_FILE, is_finished, run_dir, run_id
from offenc_bench.run.pretraining import PendingPretraining, resolve_checkpoints
from offenc_bench.suite.runs import RunSpec, Suite
from offenc_bench.suite.schema import ResourcesConfig

#: How often (seconds) a worker posts its progress and the driver redraws.
POST_EVERY_S = 1.0
#: Environment every worker starts with (unless the driver's environment says otherwise): pygame renders
#: offscreen, and rsl-rl's GitPython import stays quiet on nodes without git.
WORKER_ENV = {"SDL_VIDEODRIVER": "offscreen", "GIT_PYTHON_REFRESH": "quiet"}


class RayUnavailableError(RuntimeError):
    """``--executor ray`` without the ``ray`` package."""


class RayClusterError(RuntimeError):
    """The Ray cluster (its raylet, GCS or connection) failed under a suite; finished runs are kept."""


class InfrastructureError(RuntimeError):
    """A failure of the machine, not of the code: CUDA out of memory, an env worker killed by the system,
    an I/O error of shared storage. Ray retries a task that raises it (``--max-retries``), and a retried run
    continues from its last save; every other exception is ours, deterministic, and not retried."""


#: ``errno`` values of an ``OSError`` that the storage, not the code, caused (NFS, a full or lost disk).
TRANSIENT_ERRNOS = {"EIO", "ESTALE", "ETIMEDOUT", "ECONNRESET", "ENOSPC", "EAGAIN", "EHOSTUNREACH"}


def infrastructure_cause(error: BaseException) -> str | None:
    """Why ``error`` is the machine's failure (see :class:`InfrastructureError`), or None if it is ours."""
    import errno

    from offenc_bench.rl.env_worker import EnvWorkerDied

    name = type(error).__name__
    if name == "OutOfMemoryError" or (isinstance(error, RuntimeError) and "CUDA out of memory" in str(error)):
        return "CUDA out of memory"
    if isinstance(error, EnvWorkerDied):
        return f"an env worker process is gone ({error})"
    if isinstance(error, OSError) and errno.errorcode.get(error.errno or -1) in TRANSIENT_ERRNOS:
        return f"an I/O error of the storage ({errno.errorcode[error.errno]})"
    return None


def _retry_infrastructure(work: Any) -> Any:
    """Run ``work()``; an infrastructure failure is raised again as :class:`InfrastructureError`."""
    try:
        return work()
    except Exception as error:
        cause = infrastructure_cause(error)
        if cause is None:
            raise
        raise InfrastructureError(f"{cause}: {type(error).__name__}: {error}") from error


def task_device(device: str, gpus: float) -> str:
    """The torch device of a task that holds ``gpus`` GPUs: ``auto`` is the CPU for a task with none (it
    never looks for CUDA, whatever Ray's default for ``CUDA_VISIBLE_DEVICES`` is) and the task's GPU
    otherwise (Ray restricts ``CUDA_VISIBLE_DEVICES`` to it, and the task runs in a fresh worker, so torch
    sees that device first). A CUDA device named for a task without GPUs is refused."""
    from offenc_bench.pretrain.loop import resolve_device

    if not gpus:
        if device == "auto":
            return "cpu"
        if device.startswith("cuda"):
            raise ValueError(f"--device {device}, but the suite's resources give each task no GPU "
                             "(set resources.gpus or --gpus-per-run)")
        return device
    return str(resolve_device("cuda" if device == "auto" else device))


def check_cluster(ray: Any, needs: Mapping[str, tuple[float, float]]) -> None:
    """Refuse, before anything is submitted, a task no alive node can hold: ``needs`` maps a task kind to
    its (CPUs, GPUs). Ray would otherwise keep such a task waiting forever."""
    nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
    for kind, (cpus, gpus) in needs.items():
        if not any(n.get("CPU", 0) >= cpus and n.get("GPU", 0) >= gpus for n in nodes):
            largest = max(nodes, key=lambda n: (n.get("GPU", 0), n.get("CPU", 0)), default={})
            raise RayClusterError(
                f"no node of the Ray cluster can run a {kind} task: it asks for {cpus:g} CPU(s) and {gpus:g} "
                f"GPU(s), the largest node has {largest.get('CPU', 0):g} CPU(s) and {largest.get('GPU', 0):g} "
                "GPU(s); lower resources (--cpus-per-run, --gpus-per-run, resources.pretrain_*) or add nodes")


@dataclasses.dataclass(frozen=True)
class RayOptions:
    """How ``run --executor ray`` uses Ray (the CLI's ``--address``, ``--max-parallel``, ...)."""

    address: str | None = None  #: an existing cluster (``ray start --head`` prints it); None: start one here
    max_parallel: int | None = None  #: at most this many runs at once (None: as many as resources allow)
    cpus: float | None = None  #: override of the suite's ``resources.cpus``
    gpus: float | None = None  #: override of the suite's ``resources.gpus``
    results: Literal["shared", "driver"] = "shared"  #: see the module docstring
    max_retries: int = 2  #: retries of a task whose worker died
    num_cpus: int | None = None  #: CPUs of a Ray started here (None: Ray counts the machine's)


@dataclasses.dataclass(frozen=True)
class RunFailure:
    """A run (or the pretraining it needed) that failed under Ray, with the error to show."""

    run_id: str
    error: str


# ------------------------------------------------------------------------------------------- workers
def _worker_setup(commit: str | None, resources: ResourcesConfig) -> None:
    import torch

    from offenc_bench.results.document import pin_commit

    pin_commit(commit)  # results name the driver's commit, as the local executor's do
    torch.set_num_threads(torch_threads(resources))


def _scratch(out: str, *parts: str) -> Path:
    """A node-local folder for ``results="driver"``, the same for a retry of the same task on this node."""
    tag = hashlib.sha256(str(Path(out).resolve()).encode()).hexdigest()[:12]
    path = Path(tempfile.gettempdir(), "offenc-bench-ray", tag, *parts)
    path.mkdir(parents=True, exist_ok=True)
    return path


class _Poster:
    """Posts a task's progress to the board actor at most every :data:`POST_EVERY_S` seconds."""

    def __init__(self, board: Any, key: str) -> None:
        self.board, self.key, self.last = board, key, 0.0

    def __call__(self, force: bool = False, **fields: Any) -> None:
        now = time.monotonic()
        if force or now - self.last >= POST_EVERY_S:
            self.last = now
            self.board.post.remote(self.key, fields)


def pretrain_task(plan: PretrainPlan, path: str, out: str, mode: str, commit: str | None,
                  resources: ResourcesConfig, board: Any) -> dict[str, bytes] | str:
    """Train one checkpoint; returns its path (shared) or its files as bytes (driver)."""
    from offenc_bench.pretrain.checkpoints import STATE_SUFFIX, sidecar
    from offenc_bench.pretrain.plan import run_plan

    _worker_setup(commit, resources)
    target = Path(path) if mode == "shared" else _scratch(out, "checkpoints") / Path(path).name
    post = _Poster(board, f"pretrain {plan.spec.name}")

    def on_step(done: int, total: int, loss: float, rate: float) -> None:
        post(force=done == total, done=done, total=total, text=f"loss {loss:.4f}  {rate:.1f} clips/s")

    on_state = None
    if mode == "driver":  # resume from the newest state anywhere: this node's scratch or the one the driver keeps
        import ray

        kept = ray.get(board.latest_state.remote(target.name))
        state = sidecar(target, STATE_SUFFIX)
        if kept is not None and not target.exists() and kept[0] > _own_step(target):
            write_bytes_atomic(state, kept[1])

        def on_state(written: Path, step: int) -> None:
            board.keep_state.remote(target.name, step, written.read_bytes())

    _retry_infrastructure(lambda: run_plan(plan, target, console=Console(file=io.StringIO()), progress=False,
                                           on_step=on_step, on_state=on_state))
    if mode == "shared":
        return str(target)
    # the checkpoint and its loss curve; not the resume state, which the driver's folder never needs
    return {f.name: f.read_bytes() for f in target.parent.glob(f"{target.stem}*")
            if not f.name.endswith(".state.pt")}


def _own_step(checkpoint: Path) -> int:
    """The step of this node's own resume state for ``checkpoint`` (0 without one or with a damaged one)."""
    from offenc_bench.pretrain.checkpoints import CheckpointError, resume_step

    try:
        return resume_step(checkpoint)
    except CheckpointError:
        return 0


def references_task(spec: RunSpec, device: str, out: str, mode: str, commit: str | None,
                    resources: ResourcesConfig, board: Any) -> dict[str, bytes] | None:
    """The probe's reference rows for ``spec``'s group of runs, once, on the runs' device; in ``driver``
    mode their cache files."""
    from offenc_bench.plugins import get_registry
    from offenc_bench.run.probe.cached import PROBE_DIR, prepare_probe_references

    _worker_setup(commit, resources)
    target = Path(out) if mode == "shared" else _scratch(out, "out")
    _Poster(board, "probe references")(force=True, text="training the supervised reference row")
    prepare_probe_references(spec, get_registry(), target, device=task_device(device, resources.gpus))
    if mode == "shared":
        return None
    return {f.name: f.read_bytes() for f in (target / PROBE_DIR).glob("references-*.json")}


def run_task(spec: RunSpec, checkpoint: dict[str, bytes] | str | None, references: dict[str, bytes] | None,
             out: str, device: str, mode: str, commit: str | None, resources: ResourcesConfig,
             board: Any) -> dict[str, bytes] | None:
    """Train one run; in ``driver`` mode return its run folder's files (relative path -> bytes)."""
    from offenc_bench.plugins import get_registry
    from offenc_bench.run.probe.cached import PROBE_DIR
    from offenc_bench.run.single_run import execute_run

    _worker_setup(commit, resources)
    target = Path(out) if mode == "shared" else _scratch(out, "out")
    for name, data in (references or {}).items():  # driver mode: the group's reference rows, computed once
        if not (target / PROBE_DIR / name).exists():
            write_bytes_atomic(target / PROBE_DIR / name, data)
    if isinstance(checkpoint, dict):  # driver mode: the checkpoint came through the object store
        local = _scratch(out, "checkpoints") / Path(spec.checkpoint or "checkpoint.pt").name
        if not local.exists():
            write_bytes_atomic(local, checkpoint[local.name])
        spec = dataclasses.replace(spec, checkpoint=str(local))
    key = run_id(spec)
    post = _Poster(board, key)
    total = spec.budget.env_steps or 0
    episodes_total = 0 if total else (spec.budget.episodes or 0)  # an episode budget counts episodes instead
    started, steps, episodes, recent = time.perf_counter(), 0, 0, []

    def on_episode(episode: Any) -> None:
        nonlocal steps, episodes
        steps += episode.steps
        episodes += 1
        recent.append(episode.reward)
        del recent[:-10]
        done, of = (steps, total) if total else (episodes, episodes_total)
        post(done=done, total=of, text=f"reward (last 10) {sum(recent) / len(recent):.2f}  "
                                       f"{steps / max(time.perf_counter() - started, 1e-9):.0f} env steps/s")

    _retry_infrastructure(lambda: execute_run(spec, get_registry(), target, on_episode=on_episode,
                                              device=task_device(device, resources.gpus)))
    post(force=True, done=total, total=total, text="evaluated")
    if mode == "shared":
        return None
    folder = run_dir(target, spec)
    return {str(f.relative_to(folder)): f.read_bytes() for f in sorted(folder.rglob("*")) if f.is_file()}


def render_video_task(job: Any) -> Any:
    """Render one corpus video (:func:`offenc_bench.data.corpus.render_video`); the driver writes it."""
    from offenc_bench.data.corpus import render_video

    return _retry_infrastructure(lambda: render_video(job))


class ProgressBoard:
    """The Ray actor workers post progress to (``{task label: latest fields}``), and, in driver mode, the
    keeper of each pretraining's latest resume state (``{checkpoint name: (step, bytes)}``): a retried
    pretraining resumes from it on whichever node it lands, and the driver copies it into ``--out``."""

    def __init__(self) -> None:
        self.state: dict[str, dict[str, Any]] = {}
        self.resume: dict[str, tuple[int, bytes]] = {}
        self.unsent: set[str] = set()

    def post(self, key: str, fields: Mapping[str, Any]) -> None:
        self.state[key] = dict(fields)

    def snapshot(self) -> dict[str, dict[str, Any]]:
        return self.state

    def keep_state(self, name: str, step: int, data: bytes, from_driver: bool = False) -> None:
        if name not in self.resume or step > self.resume[name][0]:
            self.resume[name] = (step, data)
            if not from_driver:
                self.unsent.add(name)

    def latest_state(self, name: str) -> tuple[int, bytes] | None:
        return self.resume.get(name)

    def take_states(self) -> dict[str, tuple[int, bytes]]:
        """The states kept since the last call (for the driver to write into ``--out``)."""
        taken = {name: self.resume[name] for name in self.unsent}
        self.unsent.clear()
        return taken


# -------------------------------------------------------------------------------------------- driver
def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise RayUnavailableError("--executor ray needs the ray package: pip install -e '.[ray]' "
                                  "(or pip install 'offenc-bench[ray]')") from None
    return ray


def _start(ray: Any, options: RayOptions) -> bool:
    """Connect to ``options.address`` or start a local Ray; True when this call started it."""
    if ray.is_initialized():
        return False
    env = {key: os.environ.get(key, value) for key, value in WORKER_ENV.items()}
    kwargs: dict[str, Any] = {"runtime_env": {"env_vars": env}, "log_to_driver": False}
    if options.address is not None:
        ray.init(address=options.address, **kwargs)
    else:
        ray.init(num_cpus=options.num_cpus, include_dashboard=False, **kwargs)
    return True


class RaySession:
    """Ray, started (or connected to) once for a suite: the corpus render's tasks, then the runs'."""

    def __init__(self, ray: Any, options: RayOptions) -> None:
        self.ray, self.options = ray, options

    @property
    def parallel(self) -> int:
        """How many videos to render at once: the cluster's CPUs."""
        return max(1, int(self.ray.cluster_resources().get("CPU", 1)))

    def render_videos(self, jobs: Any) -> list[Any]:
        """Each video a one-CPU task, rendered where Ray places it; the results come back in job order."""
        task = self.ray.remote(render_video_task).options(
            num_cpus=1, max_retries=self.options.max_retries, retry_exceptions=[InfrastructureError])
        return self.ray.get([task.remote(job) for job in jobs])


@contextlib.contextmanager
def ray_session(options: RayOptions) -> Iterator[RaySession]:
    """Start or connect to Ray for the whole suite (shut down at the end when started here)."""
    ray = _import_ray()
    started_here = _start(ray, options)
    try:
        yield RaySession(ray, options)
    except Exception as err:
        if type(err).__module__.startswith("ray."):  # the cluster itself failed, not one of our tasks
            raise RayClusterError(f"the Ray cluster failed ({type(err).__name__}: {str(err).splitlines()[0]}); "
                                  "rerun the same command when it is back: finished runs are skipped") from None
        raise
    finally:
        if started_here:
            ray.shutdown()


class _Display:
    """The driver's progress: runs done / running / queued / failed, one line per running task."""

    def __init__(self, console: Console, total: int, env_steps: int) -> None:
        self.progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.fields[text]}"), TimeElapsedColumn(), console=console)
        self.overall = self.progress.add_task("runs", total=total, text="")
        self.lines: dict[str, TaskID] = {}
        self.env_steps, self.started, self.runs = env_steps, time.perf_counter(), total

    def update(self, board: Mapping[str, Mapping[str, Any]], running: set[str], counts: Mapping[str, int],
               steps_done: int) -> None:
        for key in [k for k in self.lines if k not in running]:
            self.progress.remove_task(self.lines.pop(key))
        live = 0
        for key in sorted(running):
            fields = board.get(key, {})
            live += int(fields.get("done", 0)) if not key.startswith("pretrain ") else 0
            if key not in self.lines:
                self.lines[key] = self.progress.add_task(f"  {key}", total=None, text="waiting for resources")
            self.progress.update(self.lines[key], completed=fields.get("done", 0), total=fields.get("total") or None,
                                 text=fields.get("text", "waiting for resources"))
        text = ", ".join(f"{n} {name}" for name, n in counts.items())
        elapsed = time.perf_counter() - self.started
        done = steps_done + live
        if self.env_steps and done > 0:
            rate = done / max(elapsed, 1e-9)
            text += f"; {rate:.0f} env steps/s in all, ~{_minutes((self.env_steps - done) / rate)} left"
        elif not self.env_steps and self.runs:  # an episode budget: time left from the runs' fractions done
            partial = sum(min(1.0, f.get("done", 0) / f["total"]) for k, f in board.items()
                          if k in running and not k.startswith("pretrain ") and f.get("total"))
            fraction = (counts.get("done", 0) + partial) / self.runs
            if fraction > 0:
                text += f"; ~{_minutes(elapsed * (1 - fraction) / fraction)} left"
        self.progress.update(self.overall, completed=counts.get("done", 0), text=text)


def _minutes(seconds: float) -> str:
    seconds = max(0.0, seconds)
    return f"{seconds / 60:.0f} min" if seconds < 5400 else f"{seconds / 3600:.1f} h"


#: Ray's exceptions for a task whose process or node went away (retried up to ``max_retries`` times).
DIED = ("WorkerCrashedError", "NodeDiedError", "OutOfMemoryError", "TaskUnschedulableError")


def _error_text(err: BaseException, retries: int = 0) -> str:
    """The task's own exception message (Ray wraps it with the worker's traceback), or why it died."""
    if type(err).__name__ in DIED:
        return (f"its worker process died ({type(err).__name__}: killed, out of memory, or its node lost) "
                f"{retries + 1} time(s); raise --max-retries to retry more often")
    cause = getattr(err, "cause", None)
    if cause is not None:
        return f"{type(cause).__name__}: {cause}"
    return str(err).strip().splitlines()[-1] if str(err).strip() else type(err).__name__


def run_on_ray(
    suite: Suite,
    registry: PluginRegistry,
    out: Path,
    plans: dict[int, PretrainPlan],
    device: str,
    console: Console,
    options: RayOptions,
    positions: set[int] | None = None,
) -> tuple[list[RunSpec], list[dict], list[RunFailure]]:
    """Pretrain and run ``suite`` as Ray tasks; returns the runs (of ``positions``, all by default), the
    result documents of those that finished, and the failures."""
    resources = run_resources(suite, options.cpus, options.gpus)
    runs, jobs = resolve_checkpoints(suite, registry, out, device, plans)
    chosen = [i for i in range(len(runs)) if positions is None or i in positions]
    if options.results == "driver":  # the results come back; the inputs are read where each task runs
        console.print("--ray-results driver: every node reads the suite's inputs at these paths, so each must "
                      f"have them there (shared storage or a copy): {', '.join(map(str, needed_inputs(suite, runs, jobs)))}",
                      highlight=False)
    with ray_session(options) as session:  # the suite's session when run_suite opened one, else its own
        results, failures = _drive(session.ray, out, device, console, options, resources, runs, jobs, chosen,
                                   registry)
    return [runs[i] for i in chosen], results, failures


def needed_inputs(suite: Suite, runs: list[RunSpec], jobs: list[PendingPretraining] = ()) -> list[Path]:
    """The files and folders a task reads that the driver does not send: the route file, the pretraining
    and probe corpora and the checkpoint files the suite names (pretrained ones travel through Ray)."""
    paths = [Path(suite.route_file).resolve()] + [Path(job.plan.data).resolve() for job in jobs]
    for spec in runs:
        paths += [Path(p).resolve() for p in (spec.probe_data, spec.probe_in_domain_data) if p]
        if spec.checkpoint and spec.checkpoint_id and spec.checkpoint_id.startswith("sha256:"):
            paths.append(Path(spec.checkpoint).resolve())
    return list(dict.fromkeys(paths))


def _entry(spec: RunSpec) -> str:
    """What a run's reference group depends on besides its encoder entry's width: one key per entry."""
    return json.dumps({"encoder": spec.encoder.identity(), "probe": spec.probe.model_dump() if spec.probe else None,
                       "data": spec.probe_data, "env": spec.env.model_dump(), "control": spec.control},
                      sort_keys=True, default=str)


def _drive(ray: Any, out: Path, device: str, console: Console, options: RayOptions,
           resources: ResourcesConfig, runs: list[RunSpec], jobs: list[PendingPretraining],
           chosen: list[int], registry: PluginRegistry) -> tuple[list[dict], list[RunFailure]]:
    """Submit the pretrainings, the probe references and the runs; collect them as they finish."""
    from offenc_bench.run.probe.cached import PROBE_DIR, reference_group

    commit = process_commit()
    mode, out_text = options.results, str(out)
    # a GPU task gets a fresh worker (max_calls=1): a reused one would keep the CUDA device it saw first
    task_options = {"num_cpus": resources.cpus, "num_gpus": resources.gpus, "max_retries": options.max_retries,
                    "retry_exceptions": [InfrastructureError], **({"max_calls": 1} if resources.gpus else {})}
    own = resources.for_pretraining()
    check_cluster(ray, {"run": (resources.cpus, resources.gpus),
                        **({"pretraining": (own.cpus, own.gpus)} if jobs else {})})
    board = ray.remote(num_cpus=0)(ProgressBoard).remote()
    common = (out_text, mode, commit, resources, board)
    # Side tasks (pretrainings, probe references) feed the runs: ref -> (display label, files' folder).
    side: dict[Any, tuple[str, Path]] = {}

    checkpoint_refs: dict[int, Any] = {}  # run index -> what its task gets for its checkpoint
    shipped: dict[str, Path] = {}  # driver mode: checkpoint name -> its path in --out, for its resume states
    for job in jobs:
        reason = job.skip_reason(runs, out, set(chosen))
        if reason is not None:
            console.print(f"{job.plan.spec.name}: {reason}", highlight=False)
            ref = ray.put(str(job.path) if mode == "shared" or not job.path.exists()
                          else {job.path.name: job.path.read_bytes()})
        else:
            console.print(f"{job.plan.spec.name}: pretraining {job.plan.config.steps} steps on {job.plan.data} "
                          f"into {job.path} (a Ray task)", highlight=False)
            if mode == "driver":
                _offer_state(board, job.path, console)
            ref = ray.remote(pretrain_task).options(**{**task_options, "num_cpus": own.cpus, "num_gpus": own.gpus,
                                                       **({"max_calls": 1} if own.gpus else {})}
                                                    ).remote(job.plan, str(job.path), out_text, mode, commit, own,
                                                             board)
            side[ref] = (f"pretrain {job.plan.spec.name}", job.path.parent)
            shipped[job.path.name] = job.path
        for i in job.runs:
            checkpoint_refs[i] = ref

    results: list[dict] = []
    failures: list[RunFailure] = []
    queue: list[int] = []
    for i in chosen:
        directory = run_dir(out, runs[i])
        if is_finished(directory):
            console.print(f"{run_id(runs[i])}: finished earlier, skipped ({directory})", highlight=False)
            results.append(load_result(directory))
        else:
            queue.append(i)

    reference_refs: dict[str, Any] = {}  # one task per group of runs that read the same reference rows
    by_entry: dict[str, str | None] = {}  # reference_group may build an encoder: once per entry, not per run
    groups: dict[int, str | None] = {}
    for i in queue:
        entry = _entry(runs[i])
        if entry not in by_entry:
            by_entry[entry] = reference_group(runs[i], registry)
        groups[i] = by_entry[entry]
    for i in queue:
        group = groups[i]
        if group is not None and group not in reference_refs:
            ref = ray.remote(references_task).options(**task_options).remote(runs[i], device, *common)
            reference_refs[group] = ref
            side[ref] = ("probe references", out / PROBE_DIR)

    remote_run = ray.remote(run_task).options(**task_options)
    known_steps = all(runs[i].budget.env_steps for i in queue)
    display = _Display(console, len(queue), sum(runs[i].budget.env_steps or 0 for i in queue) if known_steps else 0)
    limit = options.max_parallel or len(queue) or 1
    active: dict[Any, int] = {}
    finished_steps = completed = 0
    with display.progress:
        while queue or active or side:
            while queue and len(active) < limit:
                i = queue.pop(0)
                group = groups[i]
                ref = remote_run.remote(runs[i], checkpoint_refs.get(i), reference_refs.get(group) if group else None,
                                        out_text, device, mode, commit, resources, board)
                active[ref] = i
            ready, _ = ray.wait([*active, *side], num_returns=1, timeout=POST_EVERY_S)
            if shipped:
                _write_states(ray, board, shipped)
            for ref in ready:
                if ref in side:
                    _collect_side(ray, ref, *side.pop(ref), mode, console)
                    continue
                spec = runs[active.pop(ref)]
                try:
                    files = ray.get(ref)
                except Exception as err:  # noqa: BLE001 - every task failure is reported, the others go on
                    failures.append(RunFailure(run_id(spec), _error_text(err, options.max_retries)))
                    continue
                if files is not None:
                    _write_run_files(run_dir(out, spec), files)
                results.append(load_result(run_dir(out, spec)))
                finished_steps += spec.budget.env_steps or 0
                completed += 1
            running = {run_id(runs[i]) for i in active.values()} | {label for label, _ in side.values()}
            try:
                snapshot = ray.get(board.snapshot.remote(), timeout=10)
            except Exception:  # noqa: BLE001 - the progress actor is a display; the runs go on without it
                snapshot = {}
            # submitted runs that have not posted yet wait for a worker or for resources Ray has not freed
            started = sum(run_id(runs[i]) in snapshot for i in active.values())
            counts = {"done": completed, "running": started, "waiting": len(active) - started, "queued": len(queue),
                      "failed": len(failures)}
            display.update(snapshot, running, counts, finished_steps)
    for failure in failures:
        console.print(f"[red]failed:[/] {failure.run_id}: {escape(failure.error)}", highlight=False)
    return results, failures


def _collect_side(ray: Any, ref: Any, label: str, folder: Path, mode: str, console: Console) -> None:
    """A finished pretraining or references task: in driver mode its files go into ``folder`` under
    ``--out``. A failure is only shown here; the runs that need its result fail with it, and say so."""
    try:
        value = ray.get(ref)
    except Exception as err:  # noqa: BLE001
        console.print(f"[red]{label} failed:[/] {escape(_error_text(err))}", highlight=False)
        return
    if mode == "driver" and isinstance(value, dict):
        for name, data in value.items():
            write_bytes_atomic(folder / name, data)
        from offenc_bench.pretrain.checkpoints import STATE_SUFFIX, sidecar

        for name in value:
            if name.endswith(".pt"):  # the checkpoint is complete: the resume state the driver kept is spent
                sidecar(folder / name, STATE_SUFFIX).unlink(missing_ok=True)
    console.print(f"{label}: done", highlight=False)


def _offer_state(board: Any, checkpoint: Path, console: Console) -> None:
    """Driver mode: a resume state in ``--out`` from an earlier driver goes to the keeper, so the task
    resumes from it on whatever node it runs."""
    from offenc_bench.pretrain.checkpoints import STATE_SUFFIX, sidecar

    state = sidecar(checkpoint, STATE_SUFFIX)
    step = _own_step(checkpoint)
    if step:
        board.keep_state.remote(checkpoint.name, step, state.read_bytes(), True)
        console.print(f"{checkpoint.name}: resuming from step {step} ({state})", highlight=False)


def _write_states(ray: Any, board: Any, shipped: Mapping[str, Path]) -> None:
    """Driver mode: the resume states workers saved since the last look, into ``--out`` beside their
    checkpoints (a later driver, or a retry on any node, resumes from them)."""
    from offenc_bench.pretrain.checkpoints import STATE_SUFFIX, sidecar

    try:
        taken = ray.get(board.take_states.remote(), timeout=30)
    except Exception:  # noqa: BLE001 - the next look takes them; the task keeps its own copy meanwhile
        return
    for name, (_, data) in taken.items():
        if name in shipped and not shipped[name].exists():
            write_bytes_atomic(sidecar(shipped[name], STATE_SUFFIX), data)


def _write_run_files(directory: Path, files: Mapping[str, bytes]) -> None:
    """A driver-mode run's files into its folder; ``result.json`` last, so a folder with one is complete."""
    for name in sorted(files, key=lambda n: n == RESULT_FILE):
        write_bytes_atomic(directory / name, files[name])
