"""``offenc-bench plan SUITE``: the runs and pretrainings of a suite, their resources, and a predicted wall
time on given resources, from throughput measured on this machine.

The model (every number it uses is printed as its basis):

- **env**: seconds per env step, timed here (a few hundred steps of one env, resets included). Env stepping
  is CPU work on the run's own cores and is assumed to run at this machine's per-core speed elsewhere.
- **encoder**: FLOPs per clip, counted by :class:`torch.utils.flop_counter.FlopCounterMode` on the suite's
  encoder at the env's image size. On the CPU it runs at the FLOP rate timed here (a batch of ``num_envs``
  clips on as many threads as the run has CPUs, rounded up and at most this machine's; scaled by the
  run's CPUs over those threads, so by more than 1 when the run has more CPUs than this machine's threads
  and by less for a fractional share, e.g. 1.5 CPUs timed on 2 threads); on a GPU at ``gpu_tflops``
  (an assumption, default :data:`GPU_TFLOPS`: "a few thousand paper-size clips/s on one modern GPU"),
  shared by the runs on that GPU in proportion to their ``resources.gpus``.
- **update**: PPO's epochs x (forward + backward, 3x a forward) of the head, plus of the encoder for
  ``e2e``, per env step, at the same rate as the encoder.
- **evaluation**: each route driven ``episodes_per_route`` times for at most ``max_steps`` (the route's
  episode limit when unset): env + encoder per step.
- **pretraining**: steps x batch x clips per sample x 4 forward passes (forward, backward, a momentum
  encoder's forward) on the encoder's rate, one task per checkpoint, before the runs that need it.
- **probe**: per encoder entry (its probe is cached for the other heads and seeds) and probe corpus, the
  probe's clips (train plus a quarter held out) through the encoder; per reference group (corpus, width),
  the supervised reference's ``supervised_steps`` x 32 clips x 4 passes and the references' probe, on a
  ``random`` backbone of the group's width. Both are added to the first run that needs them.
- **corpus**: a ``corpus:`` block not yet rendered costs its frames at the suite env's step time here
  (the render is an env stepped by an autopilot) plus the video encoding's time per frame, before
  anything else; spread over every CPU of the cluster where runs go in parallel (Ray renders a video per
  task), in turn otherwise.
- **video decoding**: the pretraining loader decodes each clip it trains on, in ``num_workers`` worker
  processes beside the training step, so a pretraining takes the longer of its compute and its decoding
  (their sum without workers); the probe decodes its clips in the run.

The video codec's cost (ms per frame encoded, per clip decoded) and the GPU's FLOP rate are read from a
calibration (:mod:`offenc_bench.run.tools.calibration`: ``smoke --out DIR`` measures them on the machine it
checks) where one is given; without one the codec is timed here on a synthetic video and the GPU's rate
is assumed. ``plan`` prints which numbers are measured and which assumed.

A run's env steps are its ``budget.env_steps`` or, for an episode budget, ``episodes x episode.max_steps``
(an upper bound: collisions end episodes sooner). Parts of a step run one after another (the sequential
bound; the overlapped pipeline or ``env_workers`` can only do better). :func:`schedule` then places the
pretrainings and the runs, in suite order, onto the cluster's CPUs and GPUs as Ray would: each run as soon
as its encoder's pretraining has ended and its resources are free.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch

from offenc_bench.contracts import CLIP_FRAMES, STATE_KEYS
from offenc_bench.data.frame_rate import env_frame_interval
from offenc_bench.plugins import PluginRegistry
from offenc_bench.pretrain.config import LoopConfig
from offenc_bench.run.components import build_encoder, make_env_factory, probe_shapes, reduced_shape
from offenc_bench.run.execution.resources import run_resources
from offenc_bench.run.pretraining import pretrain_loader_workers
from offenc_bench.run.probe.cached import reference_width
from offenc_bench.run.tools.calibration import flops_of  # noqa: F401 - part of plan's API
from offenc_bench.suite.runs import RunSpec, Suite
from offenc_bench.suite.schema import ResourcesConfig

#: Assumed effective GPU throughput (TFLOP/s) where no GPU was measured (``smoke`` measures it:
#: ``plan --calibration``): 50 TFLOP/s is ~1,800 DPC clips/s at 128 px (28 GFLOP each: no stem max-pool)
#: and ~6,400 clips/s of the other paper-preset encoders (7.8 GFLOP: ResNet18's stem max-pool); an H100's
#: dense TF32 peak is ~10x that, so real numbers may be better.
GPU_TFLOPS = 50.0
#: Env steps timed per distinct env.
ENV_STEPS = 200
#: PPO epochs over each batch when the algorithm options do not say (the paper's RLlib config).
EPOCHS = 3
#: Forward-pass equivalents of one training step on one clip: forward, backward (2x), target forward.
PRETRAIN_PASSES = 4


@dataclasses.dataclass(frozen=True)
class Machine:
    """What the suite is to run on."""

    gpus: int = 0  #: per node
    cpus: int = 1  #: per node
    nodes: int = 1
    gpu_tflops: float = GPU_TFLOPS
    #: where ``gpu_tflops`` comes from: assumed, the command line, or a calibration's measurement
    gpu_source: str = "assumed"


@dataclasses.dataclass
class CellCost:
    """Seconds per env step of one run's parts, and the measurements behind them."""

    env_s: float
    encoder_s: float
    update_s: float
    encoder_gflop: float
    basis: str


@dataclasses.dataclass
class RunPlan:
    run_id: str
    spec: RunSpec
    steps: int
    eval_steps: int
    cost: CellCost
    resources: ResourcesConfig
    #: the probe (and reference rows) this run computes first, in seconds; 0 when others computed them
    probe_s: float = 0.0
    #: the pretraining (its index in :attr:`SuitePlan.pretrainings`) this run waits for
    after: int | None = None

    @property
    def parts(self) -> dict[str, float]:
        """Predicted seconds of each part of the run."""
        c = self.cost
        return {"env": self.steps * c.env_s, "encoder": self.steps * c.encoder_s, "update": self.steps * c.update_s,
                "evaluation": self.eval_steps * (c.env_s + c.encoder_s), "probe": self.probe_s}

    @property
    def seconds(self) -> float:
        return sum(self.parts.values())


@dataclasses.dataclass
class SuitePlan:
    runs: list[RunPlan]
    pretrainings: list[tuple[str, float, str]]  #: (name, seconds, basis)
    machine: Machine
    slots: int
    seconds: float
    measured_here: dict[str, str]
    #: (what, seconds, basis) of the probes, the reference rows and the corpus render
    side_work: list[tuple[str, float, str]] = dataclasses.field(default_factory=list)
    #: what was timed, for a plan of the same suite on another machine
    measurer: Any = None
    corpus_s: float = 0.0  #: the corpus render, before any task
    pretrain_resources: ResourcesConfig | None = None

    def wall_time(self, faster: dict[str, float] | None = None) -> float:
        """The predicted wall time, with each part named in ``faster`` (a run part, ``pretraining`` or
        ``corpus``) that many times faster (``math.inf``: free): what :func:`speed_up` asks."""
        faster = faster or {}
        own = self.pretrain_resources or ResourcesConfig()
        tasks = [Task(seconds / faster.get("pretraining", 1.0), own.cpus, own.gpus)
                 for _, seconds, _ in self.pretrainings]
        for run in self.runs:
            seconds = sum(part / faster.get(name, 1.0) for name, part in run.parts.items())
            tasks.append(Task(seconds, run.resources.cpus, run.resources.gpus, run.after))
        return self.corpus_s / faster.get("corpus", 1.0) + schedule(tasks, self.machine)


#: The parts :func:`speed_up` weighs: a run's parts, the pretrainings and the corpus render.
LEVERS = ("env", "encoder", "update", "evaluation", "probe", "pretraining", "corpus")


def speed_up(plan: SuitePlan, budget_s: float) -> list[tuple[str, float | None, float]]:
    """For each part: how many times faster it alone must get for ``plan`` to fit ``budget_s`` (None:
    not even free would do), and the wall time with it free; the parts that can do it first, the
    smallest factor first."""
    found = []
    for lever in LEVERS:
        free = plan.wall_time({lever: math.inf})
        if free >= plan.seconds * (1 - 1e-9):
            continue  # the part takes no time on the critical path
        if free > budget_s:
            found.append((lever, None, free))
            continue
        low, high = 1.0, 2.0
        while plan.wall_time({lever: high}) > budget_s:
            low, high = high, high * 2
            if high > 1e6:
                break
        for _ in range(40):  # bisect the factor to a few digits
            middle = (low + high) / 2
            low, high = (middle, high) if plan.wall_time({lever: middle}) > budget_s else (low, middle)
        found.append((lever, high, free))
    return sorted(found, key=lambda item: (item[1] is None, item[1] or 0.0, item[2]))


def _timed(fn, repeats: int) -> float:
    fn()  # warm-up: allocations, oneDNN's kernel choice
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


@dataclasses.dataclass(frozen=True)
class EnvTiming:
    """One env configuration timed here: seconds per step, its frame shape and its step interval (s)."""

    seconds: float
    frame_shape: tuple[int, ...]
    interval: float


def time_env(registry: PluginRegistry, spec: RunSpec, steps: int = ENV_STEPS) -> EnvTiming:
    """One env of ``spec``'s run timed here with random steering, resets included, with what it shows."""
    env = make_env_factory(registry, spec)(0)
    try:
        frame_shape = tuple(env.observation_space.shape)
        interval = env_frame_interval(env.metadata) or 0.1
        env.reset(seed=0)
        rng = torch.Generator().manual_seed(0)
        start = time.perf_counter()
        for _ in range(steps):
            action = (torch.rand(env.action_space.shape, generator=rng) * 2 - 1).numpy() * 0.3
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        return EnvTiming((time.perf_counter() - start) / steps, frame_shape, interval)
    finally:
        env.close()


class Measurer:
    """Measures each distinct env and (encoder, head) once, caching by configuration."""

    def __init__(self, registry: PluginRegistry, console: Any = None, threads: int | None = None,
                 calibration: Any = None) -> None:
        self.registry, self.console, self.calibration = registry, console, calibration
        self.codec_cache: dict[int, tuple[float, float, str]] = {}
        #: torch threads the encoders are timed on: the run's own count, since a run on one core timed on
        #: all of a machine's threads and scaled down is off by their (far from linear) speed-up
        self.threads = threads or torch.get_num_threads()
        self.env_cache: dict[str, EnvTiming] = {}
        self.encoder_cache: dict[str, tuple[float, float, dict, bool]] = {}
        self.cpu_flops: list[float] = []

    def _say(self, text: str) -> None:
        if self.console is not None:
            self.console.print(text, highlight=False)

    def env(self, spec: RunSpec) -> EnvTiming:
        key = repr((spec.env.model_dump(), spec.episode.model_dump()))
        if key not in self.env_cache:
            self._say(f"timing {ENV_STEPS} steps of env {spec.env.name} {spec.env.options} ...")
            self.env_cache[key] = time_env(self.registry, spec)
        return self.env_cache[key]

    def encoder(self, spec: RunSpec, frame_shape: tuple[int, ...]) -> tuple[float, float, dict, bool]:
        """(GFLOP per clip, seconds per clip here at batch num_envs, tap shapes, trainable)."""
        key = repr((spec.encoder.name, sorted(spec.encoder.options.items()), frame_shape, spec.num_envs))
        if key not in self.encoder_cache:
            self._say(f"timing encoder {spec.encoder.name} {spec.encoder.options} at {frame_shape[0]} px ...")
            encoder_spec, encoder = build_encoder(self.registry, spec.encoder, None)  # same shapes as trained
            encoder.eval()
            shapes = probe_shapes(encoder, frame_shape, encoder_spec.observation)
            if encoder_spec.observation == "state":
                clips = torch.rand(spec.num_envs, len(STATE_KEYS))
            else:
                height, width, channels = frame_shape
                clips = torch.rand(spec.num_envs, channels, CLIP_FRAMES, height, width)
            gflop = flops_of(encoder, clips[:1]) / 1e9
            before = torch.get_num_threads()
            torch.set_num_threads(self.threads)
            try:
                with torch.inference_mode():
                    seconds = _timed(lambda: encoder(clips), repeats=2) / spec.num_envs
            finally:
                torch.set_num_threads(before)
            if gflop > 0.01:
                self.cpu_flops.append(gflop * 1e9 / seconds)
            self.encoder_cache[key] = (gflop, seconds, shapes, encoder_spec.trainable)
        return self.encoder_cache[key]

    def codec(self, image_size: int) -> tuple[float, float, str]:
        """(seconds per frame encoded, seconds per clip decoded, basis) at ``image_size`` px: the
        calibration's numbers scaled by the pixels, else timed here."""
        if image_size not in self.codec_cache:
            if self.calibration is not None:
                from offenc_bench.run.tools.calibration import PAPER_IMAGE_SIZE

                scale = (image_size / PAPER_IMAGE_SIZE) ** 2
                self.codec_cache[image_size] = (
                    self.calibration.encode_ms_per_frame * scale / 1e3, self.calibration.decode_ms_per_clip * scale / 1e3,
                    f"measured by smoke on {self.calibration.host}" + (f", scaled to {image_size} px" if scale != 1 else ""))
            else:
                from offenc_bench.run.tools.calibration import codec_cost

                self._say(f"timing the video codec at {image_size} px ...")
                encode_ms, decode_ms = codec_cost(image_size)
                self.codec_cache[image_size] = (encode_ms / 1e3, decode_ms / 1e3,
                                                f"timed here on a synthetic {image_size} px video")
        return self.codec_cache[image_size]

    def cpu_rate(self) -> float:
        """The FLOP/s this machine's encoders reached on :attr:`threads` threads, the CPU's rate for every
        part."""
        return max(self.cpu_flops) if self.cpu_flops else 5e10


def _head_gflop(registry: PluginRegistry, spec: RunSpec, shapes: dict) -> float:
    head = registry.get("head", spec.head.name)
    feature_shape = reduced_shape(head, shapes)
    actor, critic = head.build(feature_shape, 2), head.build(feature_shape, 1)
    features = torch.zeros(1, *feature_shape)
    return (flops_of(actor, features) + flops_of(critic, features)) / 1e9


def _eval_steps(spec: RunSpec, interval: float) -> int:
    """Evaluation env steps: ``max_steps`` per drive, or (unset) the route's length at the env's ``speed``
    option (8 m/s unless set), capped like the evaluation itself."""
    from offenc_bench.run.scoring.evaluation import UNLIMITED_STEPS

    speed = float(spec.env.options.get("speed", 8.0))
    per_route = [spec.evaluation.max_steps or min(UNLIMITED_STEPS, math.ceil(r.length / (speed * interval)))
                 for r in spec.routes]
    return spec.evaluation.episodes_per_route * sum(per_route)


def _run_steps(spec: RunSpec) -> int:
    if spec.budget.env_steps is not None:
        return spec.budget.env_steps
    return spec.budget.episodes * spec.episode.max_steps


def plan_suite(suite: Suite, registry: PluginRegistry, machine: Machine, runs: Iterable[RunSpec] | None = None,
               cpus: float | None = None, gpus: float | None = None, console: Any = None,
               calibration: Any = None, measurer: Measurer | None = None) -> SuitePlan:
    """Predict ``suite``'s wall time on ``machine`` (see the module docstring for the model); ``calibration``
    (a :class:`~offenc_bench.run.tools.calibration.Calibration`) gives the measured video codec's cost; a
    ``measurer`` of an earlier plan of this suite is reused (nothing is timed twice)."""
    from offenc_bench.run.identity import run_id

    resources = run_resources(suite, cpus, gpus)
    if machine.gpus == 0 and resources.gpus > 0:
        # a CPU-only machine runs them on the CPU
        resources = resources.model_copy(update={"gpus": 0.0, "pretrain_gpus": 0.0})
    threads_here = torch.get_num_threads()
    timing_threads = max(1, min(threads_here, math.ceil(resources.cpus)))
    if measurer is None or measurer.threads != timing_threads:
        measurer = Measurer(registry, console, threads=timing_threads, calibration=calibration)
    chosen = list(runs if runs is not None else suite.runs())
    measured = []  # measure everything first: the CPU's rate is the fastest encoder's, known only then
    head_cache: dict[str, float] = {}
    for spec in chosen:
        env = measurer.env(spec)  # one env built and timed per env configuration, not per run
        gflop, seconds_here, shapes, trainable = measurer.encoder(spec, env.frame_shape)
        head_key = repr((spec.head.name, spec.encoder.name, sorted(spec.encoder.options.items()), env.frame_shape))
        if head_key not in head_cache:
            head_cache[head_key] = _head_gflop(registry, spec, shapes)
        measured.append((spec, env.seconds, gflop, seconds_here, head_cache[head_key], trainable, env.interval))
    cpu_rate = measurer.cpu_rate() * max(1.0, resources.cpus) / timing_threads
    plans = []
    for spec, env_s, gflop, seconds_here, head_gflop, trainable, interval in measured:
        epochs = int(spec.run_algorithm_options.get("num_learning_epochs", EPOCHS))
        update_gflop = epochs * 3 * (head_gflop + (gflop if trainable else 0.0))
        if resources.gpus > 0:
            rate = machine.gpu_tflops * 1e12 * resources.gpus
            where = f"a GPU share of {resources.gpus:g} x {machine.gpu_tflops:g} TFLOP/s"
            encoder_s = gflop * 1e9 / rate
        else:
            # this encoder's own rate here, scaled to the run's cores
            scale = timing_threads / max(1.0, resources.cpus)
            encoder_s = seconds_here * scale if gflop > 0.01 else 0.0
            rate = gflop * 1e9 / encoder_s if encoder_s > 0 else cpu_rate
            where = f"{resources.cpus:g} CPU core(s) at this machine's speed"
        cost = CellCost(env_s=env_s, encoder_s=encoder_s, update_s=update_gflop * 1e9 / rate, encoder_gflop=gflop,
                        basis=where)
        plans.append(RunPlan(run_id(spec), spec, _run_steps(spec), _eval_steps(spec, interval), cost, resources))

    side_work = _probe_costs(suite, registry, plans, measurer, cpu_rate, resources, machine)
    slots = _slots(machine, resources)
    corpus_s, corpus_basis = _corpus_cost(suite, measurer, plans, machine if slots > 1 else None)
    if corpus_s:
        side_work.append(("corpus render", corpus_s, corpus_basis))

    pretrainings = []
    feeds: dict[int, Any] = {}  # pretraining index -> the encoder entry it trains
    for _, ref in suite.encoder_entries():  # the controls' too (the oracle pretrains)
        if ref.pretrain is None:
            continue
        owner = next((p for p in plans if p.spec.encoder == ref), None)
        if owner is None:
            continue
        block = ref.pretrain.model_dump()
        steps, batch = int(block.get("steps") or 0), int(block.get("batch_size") or 16)
        scheme = registry.get("encoder", ref.name).pretrain
        clips_per_sample = 2 if scheme is not None and scheme.sampling == "pair" else 1
        flop = steps * batch * clips_per_sample * PRETRAIN_PASSES * owner.cost.encoder_gflop * 1e9
        own = resources.for_pretraining()
        rate = (machine.gpu_tflops * 1e12 * own.gpus if own.gpus > 0 and machine.gpus
                else cpu_rate * max(1.0, own.cpus) / max(1.0, resources.cpus))
        compute_s = flop / rate
        # decoding: every clip trained on, in the loader's workers (at most the task's CPUs) beside the step
        _, decode_s, codec_basis = measurer.codec(_corpus_size(
            suite, suite.resolve_path(block["data"]) if block.get("data") else None))
        declared = pretrain_loader_workers(suite, block.get("num_workers"))
        workers = int(declared if declared is not None else LoopConfig.num_workers)
        decoders = max(1, min(workers, math.floor(own.cpus))) if workers else 1
        decoding_s = steps * batch * clips_per_sample * decode_s / decoders
        seconds = max(compute_s, decoding_s) if workers else compute_s + decoding_s
        basis = (f"{steps} steps x {batch} x {clips_per_sample} clip(s): compute {hours(compute_s)} ("
                 f"{PRETRAIN_PASSES} passes x {owner.cost.encoder_gflop:.2f} GFLOP), decoding {hours(decoding_s)} ("
                 f"{decode_s * 1e3:.2f} ms/clip, {codec_basis}, on {decoders} loader worker(s)"
                 f"{'' if workers else ', in the training process'}); "
                 f"{'decoding' if decoding_s > compute_s else 'compute'} bounds it")
        pretrainings.append((ref.name, seconds, basis))
        feeds[len(pretrainings) - 1] = ref

    own = resources.for_pretraining()
    for run in plans:  # a run waits for the pretraining of its encoder entry, as under the Ray executor
        run.after = next((i for i, ref in feeds.items() if ref == run.spec.encoder), None)
    here = {"torch threads here": str(threads_here),
            "encoders timed on": f"{timing_threads} thread(s)",
            "CPU rate here": f"{measurer.cpu_rate() / 1e9:.1f} GFLOP/s (the fastest encoder forward on "
                             f"{timing_threads} thread(s))"}
    result = SuitePlan(plans, pretrainings, machine, slots, 0.0, here, side_work, measurer,
                       corpus_s=corpus_s, pretrain_resources=own)
    result.seconds = result.wall_time()
    return result


def _probe_costs(suite: Suite, registry: PluginRegistry, plans: list[RunPlan], measurer: Measurer,
                 cpu_rate: float, resources: ResourcesConfig, machine: Machine) -> list[tuple[str, float, str]]:
    """Each entry's probe and each reference group's rows, added to the first run that computes them."""
    from offenc_bench.run.probe.references import SUPERVISED_BATCH, SUPERVISED_STEPS

    rate = (machine.gpu_tflops * 1e12 * resources.gpus if resources.gpus > 0 else cpu_rate)
    probes: dict[str, list] = {}  # entry -> [seconds in all, runs that probe, basis]
    lines, seen_groups = [], set()
    for run in plans:
        spec = run.spec
        if spec.probe is None or spec.control:
            continue
        clips = spec.probe.clips + max(8, spec.probe.clips // 4)
        corpora = 2 if spec.probe_in_domain_data is not None else 1
        entry = repr((spec.encoder.identity(), spec.checkpoint_id))
        trainable = registry.get("encoder", spec.encoder.name).trainable  # probed after its own training
        if entry not in probes or trainable:
            _, decode_s, _ = measurer.codec(_corpus_size(
                suite, Path(spec.probe_data) if spec.probe_data else None))
            seconds = corpora * clips * (run.cost.encoder_gflop * 1e9 / rate + decode_s)
            run.probe_s += seconds
            total = probes.setdefault(entry, [0.0, 0, f"{corpora} corpus x {clips} clips x ("
                                                       f"{run.cost.encoder_gflop:.2f} GFLOP + decoding "
                                                       f"{decode_s * 1e3:.2f} ms)", spec.encoder.name])
            total[0], total[1] = total[0] + seconds, total[1] + 1
        frame = measurer.env(spec).frame_shape
        width = reference_width(registry, spec.encoder)
        group = repr((spec.probe.model_dump(), spec.probe_data, spec.probe_in_domain_data, width, frame))
        if group in seen_groups:
            continue
        seen_groups.add(group)
        reference_gflop = _reference_gflop(registry, width, frame)
        steps = SUPERVISED_STEPS if spec.probe.supervised_steps is None else spec.probe.supervised_steps
        flop = corpora * (steps * SUPERVISED_BATCH * PRETRAIN_PASSES + 2 * clips) * reference_gflop * 1e9
        run.probe_s += flop / rate
        lines.append((f"probe references (width {width}, {frame[0]} px)", flop / rate,
                      f"{corpora} corpus x ({steps} steps x {SUPERVISED_BATCH} x {PRETRAIN_PASSES} passes + "
                      f"{2 * clips} clips) x {reference_gflop:.2f} GFLOP"))
    for seconds, count, basis, name in probes.values():
        lines.append((f"probe of {name}" + (f" ({count} runs, in all)" if count > 1 else ""), seconds, basis))
    return lines


def _reference_gflop(registry: PluginRegistry, width: int, frame: tuple[int, ...]) -> float:
    """GFLOP per clip of the references' backbone: a ``random`` encoder of ``width`` at ``frame``."""
    backbone = registry.get("encoder", "random").build(width=width).eval()
    height, wide, channels = frame
    return flops_of(backbone, torch.rand(1, channels, CLIP_FRAMES, height, wide)) / 1e9


def _corpus_size(suite: Suite, data: Path | None) -> int:
    """The frame size (px) of the videos a pretraining or probe reads: its ``corpus:`` block's, else the
    paper's 128 (BDD100K and other footage are decoded at their own size, mostly larger)."""
    from offenc_bench.suite.corpus import corpus_dirs

    if data is not None:
        target = data.resolve()
        for folder, block in zip(corpus_dirs(suite), suite.config.corpora):
            if folder.resolve() == target:
                return block.image_size
    return 128


def _corpus_cost(suite: Suite, measurer: Measurer, plans: list[RunPlan],
                 parallel: Machine | None) -> tuple[float, str]:
    """Seconds to render the suite's corpora that are not rendered yet: the suite env's step time and the
    video encoding per frame, spread over ``parallel``'s CPUs (Ray's tasks) or in turn (None)."""
    from offenc_bench.suite.corpus import block_is_rendered

    if not plans:
        return 0.0, ""
    env_s = plans[0].cost.env_s
    seconds, frames, codec_basis = 0.0, 0, ""
    for index, block in enumerate(suite.config.corpora):
        try:
            if block_is_rendered(suite, index):
                continue
        except Exception:  # noqa: BLE001 - a folder of other settings: validate says so; counted as to render
            pass
        count = round(block.hours * 3600 * block.fps)
        encode_s, _, codec_basis = measurer.codec(block.image_size)
        frames += count
        seconds += count * (env_s + encode_s)
    if not frames:
        return 0.0, ""
    cpus = parallel.cpus * parallel.nodes if parallel is not None else 1
    where = (f"as Ray tasks on {cpus} CPUs (in turn, with `run` alone: {hours(seconds)})" if cpus > 1
             else "in turn, in the driver")
    return seconds / cpus, (f"{frames:,} frames x ({env_s * 1e3:.2f} ms per env step timed here + the encoding, "
                            f"{codec_basis}), {where}")


def _slots(machine: Machine, resources: ResourcesConfig) -> int:
    """Runs at once: what the CPUs and (where runs take a GPU share) the GPUs of every node allow."""
    per_node = math.floor(machine.cpus / resources.cpus + 1e-9)
    if resources.gpus > 0:
        per_node = min(per_node, math.floor(machine.gpus / resources.gpus + 1e-9))
    return max(1, per_node) * machine.nodes


@dataclasses.dataclass(frozen=True)
class Task:
    """A pretraining or a run for :func:`schedule`: how long, what it holds, which task it waits for."""

    seconds: float
    cpus: float
    gpus: float
    after: int | None = None


def schedule(tasks: list[Task], machine: Machine) -> float:
    """When the last of ``tasks`` ends: each starts, in list order, as soon as the task it waits for has
    ended and the cluster's free CPUs and GPUs (summed over nodes) hold it, as Ray places tasks."""
    free_cpus, free_gpus = float(machine.cpus * machine.nodes), float(machine.gpus * machine.nodes)
    for task in tasks:
        if task.cpus > machine.cpus or task.gpus > max(machine.gpus, 0):
            raise ValueError(f"a task needs {task.cpus:g} CPUs and {task.gpus:g} GPUs, more than one node has "
                             f"({machine.cpus} CPUs, {machine.gpus} GPUs)")
    ended: dict[int, float] = {}
    running: list[tuple[float, int]] = []
    waiting = list(range(len(tasks)))
    now = 0.0
    while waiting or running:
        for i in list(waiting):
            task = tasks[i]
            ready = task.after is None or task.after in ended
            if ready and task.cpus <= free_cpus + 1e-9 and task.gpus <= free_gpus + 1e-9:
                free_cpus, free_gpus = free_cpus - task.cpus, free_gpus - task.gpus
                heapq.heappush(running, (now + task.seconds, i))
                waiting.remove(i)
        if not running:
            raise ValueError("a task waits for a task that never runs")
        now, i = heapq.heappop(running)
        ended[i] = now
        free_cpus, free_gpus = free_cpus + tasks[i].cpus, free_gpus + tasks[i].gpus
    return now


def bottleneck(plan: SuitePlan) -> tuple[str, float]:
    """The part (env, encoder, update, evaluation) with the largest share of all runs' time, and its share."""
    totals: dict[str, float] = {}
    for run in plan.runs:
        for part, seconds in run.parts.items():
            totals[part] = totals.get(part, 0.0) + seconds
    whole = sum(totals.values()) or 1.0
    part = max(totals, key=totals.get)
    return part, totals[part] / whole


def hours(seconds: float) -> str:
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.0f} min"
