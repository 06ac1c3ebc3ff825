"""Turn one suite entry into a trained agent and its result files.

``check_suite`` builds every encoder, head and the env once before any training starts, so a bad option
fails in seconds with the suite line that caused it; it also checks each encoder's ``checkpoint`` (the
file exists and fits the scheme and options) and ``pretrain`` block (options, data folder, objective).
``prepare_checkpoints`` then pretrains the checkpoints that unfinished runs need and are not cached yet.
``execute_run`` does one run:
seed -> encoder (frozen unless trainable; from its checkpoint) -> feature shapes -> head -> envs ->
algorithm -> evaluation episodes (CARLA route records) -> probe -> results.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from rich.console import Console

from offenc_bench.console import log_console
from offenc_bench.contracts import CLIP_FRAMES, STATE_KEYS, EncoderSpec, EpisodeRecord, HeadSpec, TrainJob
from offenc_bench.data.frame_rate import clip_stride, env_frame_interval, frame_stride
from offenc_bench.locking import exclusive
from offenc_bench.plugins import PluginRegistry
from offenc_bench.pretrain.checkpoints import CheckpointError, file_digest
from offenc_bench.pretrain.loop import (
    OptionError,
    PretrainPlan,
    check_pretrain_options,
    plan_pretraining,
    run_plan,
    split_settings,
)
from offenc_bench.pretrain.onnx_io import OnnxRuntimeEncoder, export_encoder, load_onnx_encoder
from offenc_bench.results.document import build_result, write_result
from offenc_bench.rl.seeding import seed_everything
from offenc_bench.run.carla_scores import RULES, global_record, route_record
from offenc_bench.run.evaluation import UNLIMITED_STEPS, run_evaluation
from offenc_bench.run.identity import RESUME_FILE, file_stem, is_finished, run_dir, run_id, write_json_atomic
from offenc_bench.run.taps import check_taps
from offenc_bench.suite.config import EncoderRef, PluginRef, RunSpec, Suite
from offenc_bench.suite.corpus import corpus_loc, is_pending_data

#: Where a suite's pretrained checkpoints are cached, under the run output directory.
CHECKPOINT_DIR = "checkpoints"
#: Where frozen encoders' linear probes are cached (one per encoder entry, not per run).
PROBE_DIR = "probes"


def make_env_factory(registry: PluginRegistry, spec: RunSpec) -> Callable[[int], Any]:
    """``factory(index) -> gymnasium.Env`` for the run's env, routes, episode rules and options."""
    env_spec = registry.get("env", spec.env.name)

    def factory(index: int) -> Any:
        return env_spec.make(
            routes=list(spec.routes), max_steps=spec.episode.max_steps, reward=spec.reward, **spec.env.options
        )

    return factory


def build_encoder(
    registry: PluginRegistry, ref: PluginRef, checkpoint: str | Path | None = None
) -> tuple[EncoderSpec, torch.nn.Module]:
    """Build an encoder (from ``checkpoint`` when given); a frozen one is put in eval mode with gradients
    off (the harness's job)."""
    spec: EncoderSpec = registry.get("encoder", ref.name)
    options = dict(ref.options)
    if checkpoint is not None:
        options["checkpoint"] = str(checkpoint)
    module = spec.build(**options)
    if not isinstance(module, torch.nn.Module):
        raise TypeError(f"encoder {ref.name!r}: build() returned {type(module).__name__}, not a torch.nn.Module")
    if not spec.trainable:
        module.eval().requires_grad_(False)
    return spec, module


def probe_shapes(
    encoder: torch.nn.Module, frame_shape: tuple[int, ...], observation: str = "frames"
) -> dict[str, list[int]]:
    """One forward pass on two random clips (for a state encoder: two random ``driving_state`` vectors),
    checked against the tap contract (:func:`offenc_bench.run.taps.check_taps`): the shapes of every feature
    tap, batch axis dropped.

    Random clips, not zeros: on a constant input a pooled ``proj`` could not be told from a learned one.
    """
    generator = torch.Generator().manual_seed(0)
    if observation == "state":
        inputs = torch.rand(2, len(STATE_KEYS), generator=generator)
    else:
        height, width, channels = frame_shape
        inputs = torch.rand(2, channels, CLIP_FRAMES, height, width, generator=generator)
    was_training = encoder.training
    encoder.eval()
    try:
        with torch.inference_mode():
            taps = encoder(inputs)
    finally:
        encoder.train(was_training)
    check_taps(taps, batch=2, observation=observation)
    return {name: list(t.shape[1:]) for name, t in taps.items()}


class MissingTapError(ValueError):
    """A head reads a feature tap the encoder does not return (e.g. ``pro1d`` on an encoder without ``proj``)."""


def reduced_shape(head: HeadSpec, shapes: dict[str, list[int]]) -> tuple[int, ...]:
    """The shape ``head.reduce`` makes of taps with ``shapes`` (batch axis dropped).

    Raises :class:`MissingTapError` when the encoder lacks the tap the head reads.
    """
    if head.tap not in shapes:
        why = {"proj": " (it has no learned projection layer)",
               "state": " (the 'state' tap is the state control's; its heads are fc_s and fc_xl)"}.get(head.tap, "")
        if "state" in shapes:
            why = " (it is a state encoder: it pairs with the heads that read 'state', fc_s and fc_xl)"
        raise MissingTapError(
            f"head {head.name!r} reads the {head.tap!r} tap, and this encoder returns only {sorted(shapes)}{why}"
        )
    taps = {name: torch.zeros(1, *shape) for name, shape in shapes.items()}
    return tuple(head.reduce(taps).shape[1:])


def job_options(spec: RunSpec) -> dict[str, Any]:
    """``TrainJob.options``: the suite's algorithm options, plus the runtime ``env_workers`` when asked for."""
    return {**spec.run_algorithm_options, **({"env_workers": spec.env_workers} if spec.env_workers else {})}


def _schemes(registry: PluginRegistry) -> str:
    return ", ".join(n for n in registry.names("encoder") if registry.get("encoder", n).pretrain is not None)


#: The env step of each suite env config seen in this process (building an env to ask costs ~0.1-1 s).
_FRAME_INTERVALS: dict[str, float] = {}


def suite_frame_interval(suite: Suite, registry: PluginRegistry) -> float:
    """Seconds between two steps of the suite's env (``1 / metadata["render_fps"]``): the frame interval
    of the RL frame stack, which pretraining and probe clips must share (:mod:`offenc_bench.data.frame_rate`)."""
    key = _env_key(suite)
    if key not in _FRAME_INTERVALS:
        try:
            env = make_env_factory(registry, suite.runs()[0])(0)
            try:
                _remember_frame_interval(suite, env)
            finally:
                env.close()
        except (ValueError, TypeError) as err:
            raise suite.error(("env", "options"), str(err)) from None
    return _FRAME_INTERVALS[key]


def _env_key(suite: Suite) -> str:
    return json.dumps([suite.config.env.model_dump(), str(suite.route_file), suite.config.routes.ids], sort_keys=True)


def _remember_frame_interval(suite: Suite, env: Any) -> None:
    """Cache the step of ``env``, an env built from the suite's env config (see :func:`suite_frame_interval`)."""
    _FRAME_INTERVALS[_env_key(suite)] = env_frame_interval(env.metadata, f"env {suite.config.env.name!r}")


def pretrain_loader_workers(suite: Suite, declared: int | None) -> int | None:
    """A pretraining's data-loader workers: the block's ``num_workers``; else, where the suite declares
    ``resources.pretrain_cpus``, all but one of them (decoding the clips bounds a paper-size pretraining:
    ``plan``); else None (the loop's default). An execution setting: no checkpoint or run id depends on it."""
    if declared is not None:
        return declared
    resources = suite.config.resources
    if resources is not None and resources.pretrain_cpus:
        return max(1, math.floor(resources.pretrain_cpus) - 1)
    return None


def _pretrain_settings(suite: Suite, index: int, frame_interval: float) -> tuple[Path, dict[str, Any]]:
    """Entry ``index``'s (of :meth:`Suite.encoder_entries`) pretrain data folder (resolved) and its other
    settings, ``image_size`` defaulting to the env's so the encoder is pretrained at the resolution it
    will see, and ``frame_interval`` set to the env's step so it is pretrained on the time scale it will
    see."""
    at, ref = suite.encoder_entries()[index]
    settings = ref.pretrain.model_dump()
    data = suite.resolve_path(settings.pop("data"))
    env_size = suite.config.env.options.get("image_size")
    if "image_size" not in settings and isinstance(env_size, int) and not isinstance(env_size, bool):
        settings["image_size"] = env_size
    if settings.get("frame_interval") is None:  # absent or null: the env's step
        settings["frame_interval"] = frame_interval
    workers = pretrain_loader_workers(suite, settings.get("num_workers"))
    if workers is not None:
        settings["num_workers"] = workers
    given = settings["frame_interval"]
    if isinstance(given, int | float) and not isinstance(given, bool) and abs(given - frame_interval) > 1e-9:
        raise suite.error(
            (*at, "pretrain", "frame_interval"),
            f"{given:g} s, but the env {suite.config.env.name!r} steps every {frame_interval:g} s, so the frozen "
            "encoder would see motion at another speed than it learned; remove frame_interval (it defaults to "
            "the env's step) or change the env's dt",
        )
    return data, settings


def plan_encoder_pretraining(
    suite: Suite, registry: PluginRegistry, index: int, device: str | None = None
) -> PretrainPlan | None:
    """The :class:`~offenc_bench.pretrain.loop.PretrainPlan` of encoder entry ``index``'s ``pretrain`` block
    (an index of :meth:`Suite.encoder_entries`: the ``encoders``, then the controls' encoders).

    ``data`` is relative to the suite file; ``image_size`` defaults to the env's. When ``data`` is one of
    the suite's corpora and not rendered yet, only the options are checked and None is returned (``run``
    renders the corpus first). Errors point at the block's line and field.
    """
    at, ref = suite.encoder_entries()[index]
    loc = (*at, "pretrain")
    if ref.pretrain is None:
        raise ValueError(f"encoder entry {index} has no pretrain block")
    spec: EncoderSpec = registry.get("encoder", ref.name)
    if spec.pretrain is None:
        raise suite.error(loc, f"encoder {ref.name!r} has no pretraining scheme; schemes: {_schemes(registry)}")
    data, settings = _pretrain_settings(suite, index, suite_frame_interval(suite, registry))
    try:
        if is_pending_data(suite, data):
            check_pretrain_options(spec, ref.options, settings, device)
            return None
        return plan_pretraining(spec, data, ref.options, settings, device)
    except OptionError as err:
        raise suite.error((*loc, err.key) if err.key else loc, str(err)) from None
    except (ValueError, TypeError) as err:
        raise suite.error((*at, "options"), f"encoder {ref.name!r}: {err}") from None


def plan_suite_pretraining(
    suite: Suite, registry: PluginRegistry, device: str | None = None
) -> dict[int, PretrainPlan]:
    """Plans of every encoder entry with a ``pretrain`` block, by index of :meth:`Suite.encoder_entries`
    (those whose data is a not-yet-rendered corpus of the suite are checked but left out)."""
    plans = {i: plan_encoder_pretraining(suite, registry, i, device)
             for i, (_, ref) in enumerate(suite.encoder_entries()) if ref.pretrain is not None}
    return {i: plan for i, plan in plans.items() if plan is not None}


def _checkpoint_file(suite: Suite, registry: PluginRegistry, index: int) -> Path:
    """An entry's ``checkpoint``, resolved against the suite file; it must exist and have a scheme."""
    ref: EncoderRef = suite.config.encoders[index]
    loc = ("encoders", index, "checkpoint")
    spec: EncoderSpec = registry.get("encoder", ref.name)
    if spec.pretrain is None:
        raise suite.error(loc, f"encoder {ref.name!r} is not pretrained, so it loads no checkpoint; "
                               f"schemes that do: {_schemes(registry)}")
    path = suite.resolve_path(ref.checkpoint or "")
    if not path.is_file():
        raise suite.error(loc, f"checkpoint file {str(path)!r} not found (paths are relative to the suite file); "
                               f"write one with `offenc-bench pretrain --scheme {ref.name} --out FILE`")
    return path


def _reads_state(suite: Suite, registry: PluginRegistry) -> bool:
    """Whether some encoder or control of the suite reads the env's ``driving_state``."""
    refs = [*suite.config.encoders, *(c.encoder for c in suite.config.controls)]
    return any(registry.get("encoder", ref.name).observation == "state" for ref in refs)


def _validate_algorithm_options(suite: Suite, spec: RunSpec, validate: Callable[[dict[str, Any]], Any]) -> None:
    """Check the options exactly as the runs will pass them (``TrainJob.options``): the suite's alone, then
    each head's with its ``head_options`` rules over them; a failure is blamed on the first rule that,
    added in order, makes the head's options fail."""
    def check(options_of: RunSpec) -> str | None:
        try:
            validate(job_options(options_of))
        except (ValueError, TypeError) as err:
            return str(err)
        return None

    problem = check(dataclasses.replace(spec, head_algorithm_options={}))
    if problem is not None:
        raise suite.error(("algorithm", "options"), problem)
    rules = suite.config.algorithm.head_options
    heads = dict.fromkeys(run.head.name for run in suite.runs())
    for head in heads:
        options: dict[str, Any] = {}
        for i, rule in enumerate(rules):
            if not rule.matches(head):
                continue
            options = {**options, **rule.options}
            problem = check(dataclasses.replace(spec, head_algorithm_options=options))
            if problem is not None:
                raise suite.error(("algorithm", "head_options", i, "options"), f"for head {head!r}: {problem}")


def check_suite(
    suite: Suite, registry: PluginRegistry, plans: dict[int, PretrainPlan] | None = None
) -> dict[str, Any]:
    """Build the env once, every encoder and every head on every encoder's features.

    Each encoder's ``checkpoint`` must exist and load; each ``pretrain`` block is planned (``plans``
    from :func:`plan_suite_pretraining`, made here when not given): options, data folder, objective.

    Returns what it found (frame shape, per-encoder shapes, per-pair feature shapes, each pretrain
    block's data and cache file) and raises the suite's :class:`~offenc_bench.suite.config.SuiteError` naming
    the field of the first problem.
    """
    spec = suite.runs()[0]
    try:
        env = make_env_factory(registry, spec)(0)
        try:
            frame_shape = tuple(env.observation_space.shape)
            _remember_frame_interval(suite, env)  # built anyway: no second env just to ask its step
            if _reads_state(suite, registry) and "driving_state" not in env.reset(seed=0)[1]:
                raise ValueError(f"env {suite.config.env.name!r} gives no info['driving_state'], which the state "
                                 "control reads (see offenc_bench.contracts.STATE_KEYS); drop the control")
        finally:
            env.close()
    except (ValueError, TypeError) as err:
        raise suite.error(("env", "options"), str(err)) from None
    interval = suite_frame_interval(suite, registry)
    for index, corpus in enumerate(suite.config.corpora):  # corpora `run` renders: frames on the env's time scale
        loc = corpus_loc(suite, index, "fps")
        try:
            frame_stride(corpus.fps, interval, f"the corpus ({corpus.fps} fps) for env {suite.config.env.name!r} "
                                               f"(one step every {interval:g} s)")
        except ValueError as err:
            raise suite.error(loc, str(err)) from None
        if corpus.in_domain:  # the RL env's own frames: its frame size, one frame per env step
            at = loc[:-1]
            if abs(corpus.fps * interval - 1.0) > 1e-9:
                raise suite.error((*at, "fps"), f"an in_domain corpus records one frame per env step: fps must "
                                                f"be {1 / interval:g} (the env steps every {interval:g} s)")
            if corpus.image_size != frame_shape[0]:
                raise suite.error((*at, "image_size"), f"an in_domain corpus records the env's own frames: "
                                                       f"image_size must be {frame_shape[0]}, the env's")
    algorithm = registry.get("algorithm", spec.algorithm)
    if algorithm.validate is not None:
        _validate_algorithm_options(suite, spec, algorithm.validate)
    # fail now, not after the first run has trained (unless `run` is yet to render the probe's corpus)
    probe_corpora = [] if spec.probe is None else [("data", spec.probe_data)]
    if spec.probe_in_domain_data is not None:
        probe_corpora.append(("in_domain", spec.probe_in_domain_data))
    for field, folder in probe_corpora:
        if is_pending_data(suite, folder):
            continue
        from offenc_bench.data import open_source

        try:
            probe_source = open_source(folder)
        except (OSError, ValueError) as err:
            raise suite.error(("probe", field), f"{err}; render a corpus with `offenc-bench make-videos`") from None
        if not probe_source.has_labels or "val" not in probe_source.splits:
            raise suite.error(("probe", field), f"{folder} is not a labelled corpus with a val split; "
                                                 "render one with `offenc-bench make-videos` (2 videos or more)")
        try:  # probe clips on the RL frame stack's time scale
            clip_stride(probe_source, suite_frame_interval(suite, registry))
        except ValueError as err:
            raise suite.error(("probe", field), str(err)) from None
    found: dict[str, Any] = {"frame_shape": list(frame_shape), "encoders": {}, "features": {}, "pretrain": {}}
    plans = plan_suite_pretraining(suite, registry) if plans is None else plans
    for i, ref in enumerate(suite.config.encoders):
        if ref.backend == "onnxruntime" and registry.get("encoder", ref.name).trainable:
            raise suite.error(("encoders", i, "backend"), f"encoder {ref.name!r} is trained by the RL loss; "
                                                          "only frozen encoders can run on onnxruntime")
        if ref.backend == "onnxruntime" and registry.get("encoder", ref.name).observation == "state":
            raise suite.error(("encoders", i, "backend"), f"encoder {ref.name!r} reads the env's state vector, "
                                                          "not clips; it has no ONNX export (remove backend)")
        checkpoint = _checkpoint_file(suite, registry, i) if ref.checkpoint is not None else None
        if ref.pretrain is not None:
            found["pretrain"][ref.name] = _pretrain_summary(suite, registry, i, plans)
        try:
            encoder_spec, encoder = build_encoder(registry, ref, checkpoint)
            shapes = probe_shapes(encoder, frame_shape, encoder_spec.observation)
        except CheckpointError as err:
            raise suite.error(("encoders", i, "checkpoint"), str(err)) from None
        except (ValueError, TypeError, RuntimeError, OSError) as err:  # OSError: a file an option names
            raise suite.error(("encoders", i), f"encoder {ref.name!r} with options {ref.options}: {err}") from None
        found["encoders"][ref.name] = shapes
        for j, head_ref in enumerate(suite.config.heads):
            if not suite.config.runs_pair(ref.name, head_ref.name):
                continue
            head: HeadSpec = registry.get("head", head_ref.name)
            try:
                shape = reduced_shape(head, shapes)
                head.build(shape, 1)
            except MissingTapError as err:
                raise suite.error(
                    ("heads", j), f"{err}: encoder {ref.name!r} cannot feed head {head_ref.name!r}. Leave the pair "
                    f"out with `exclude: [{{encoder: {ref.name}, head: {head_ref.name}}}]` (patterns such as "
                    f"\"{head_ref.name.split('_')[0]}_*\" work), or drop the head"
                ) from None
            except (ValueError, TypeError, RuntimeError) as err:
                raise suite.error(
                    ("heads", j), f"head {head_ref.name!r} on encoder {ref.name!r} features {shapes}: {err}"
                ) from None
            found["features"][f"{ref.name}/{head_ref.name}"] = list(shape)
    for i, control in enumerate(suite.config.controls):
        loc = ("controls", i)
        if control.encoder.pretrain is not None:  # the oracle: pretrained, but shown and run as a control
            found["pretrain"][control.encoder.name] = _pretrain_summary(
                suite, registry, len(suite.config.encoders) + i, plans)
        try:
            encoder_spec, encoder = build_encoder(registry, control.encoder)
            shapes = probe_shapes(encoder, frame_shape, encoder_spec.observation)
            head = registry.get("head", control.head.name)
            shape = reduced_shape(head, shapes)
            head.build(shape, 1)
        except (ValueError, TypeError, RuntimeError) as err:
            raise suite.error(loc, f"control {control.encoder.name} x {control.head.name}: {err}") from None
        found["features"][f"{control.encoder.name}/{control.head.name}"] = list(shape)
    return found


def _pretrain_summary(suite: Suite, registry: PluginRegistry, index: int,
                      plans: dict[int, PretrainPlan]) -> dict[str, Any]:
    """What ``validate`` shows of entry ``index``'s (:meth:`Suite.encoder_entries`) pretrain block."""
    ref = suite.encoder_entries()[index][1]
    if index in plans:
        plan = plans[index]
        return {"data": str(plan.data), "videos": len(plan.source), "steps": plan.config.steps,
                "image_size": plan.config.image_size, "checkpoint": f"{file_stem(ref.name)}-{plan.key}.pt"}
    # its data is a corpus of the suite, rendered by `run` first; plan_suite_pretraining already checked
    # its options, so only the loop settings are shown here
    data, settings = _pretrain_settings(suite, index, suite_frame_interval(suite, registry))
    cfg, _ = split_settings(registry.get("encoder", ref.name), settings)
    return {"data": str(data), "videos": None, "steps": cfg.steps, "image_size": cfg.image_size,
            "checkpoint": f"{file_stem(ref.name)}-<key once the corpus exists>.pt"}


def _entry_key(ref: PluginRef) -> str:
    return json.dumps(ref.identity() if isinstance(ref, EncoderRef) else ref.model_dump(), sort_keys=True)


@dataclasses.dataclass(frozen=True)
class PendingPretraining:
    """One checkpoint a suite's ``pretrain`` block asks for: its plan, its cache file and the runs it feeds
    (their indices in the suite's run order)."""

    plan: PretrainPlan
    path: Path
    runs: tuple[int, ...]

    def skip_reason(self, runs: list[RunSpec], out: Path, positions: set[int] | None = None) -> str | None:
        """Why it need not be trained (cached, or every run of ``positions`` using it is finished)."""
        if self.path.exists():
            return f"pretrained checkpoint cached, skipped ({self.path})"
        mine = [i for i in self.runs if positions is None or i in positions]
        if all(is_finished(run_dir(out, runs[i])) for i in mine):
            return f"every run using it is finished; not pretraining {self.path.name}"
        return None


def resolve_checkpoints(
    suite: Suite,
    registry: PluginRegistry,
    out: Path,
    device: str = "cpu",
    plans: dict[int, PretrainPlan] | None = None,
) -> tuple[list[RunSpec], list[PendingPretraining]]:
    """The suite's runs with each encoder's checkpoint file filled in, and the pretrainings behind them.

    An entry's ``checkpoint`` is used as is (identified by its SHA-256). A ``pretrain`` block's
    checkpoint is ``OUT/checkpoints/<scheme>-<key>.pt``, ``key`` hashing the data fingerprint and the
    resolved configuration; entries with the same block share one. Nothing is trained here.
    """
    plans = plan_suite_pretraining(suite, registry, device) if plans is None else plans
    weights: dict[str, tuple[str, str]] = {}
    pending: dict[str, tuple[PretrainPlan, Path]] = {}
    for i, (_, ref) in enumerate(suite.encoder_entries()):
        key = _entry_key(ref)
        if key in weights:
            continue
        if ref.checkpoint is not None:
            path = _checkpoint_file(suite, registry, i)
            weights[key] = (str(path), f"sha256:{file_digest(path)}")
        elif i in plans:
            name = f"{file_stem(ref.name)}-{plans[i].key}"
            path = Path(out) / CHECKPOINT_DIR / f"{name}.pt"
            weights[key] = (str(path), name)
            pending[key] = (plans[i], path)
    runs = []
    for run in suite.runs():
        path, ident = weights.get(_entry_key(run.encoder), (None, None))
        runs.append(dataclasses.replace(run, checkpoint=path, checkpoint_id=ident))
    jobs = [
        PendingPretraining(plan, path, tuple(i for i, r in enumerate(runs) if _entry_key(r.encoder) == key))
        for key, (plan, path) in pending.items()
    ]
    return runs, jobs


def prepare_checkpoints(
    suite: Suite,
    registry: PluginRegistry,
    out: Path,
    device: str = "cpu",
    console: Console | None = None,
    plans: dict[int, PretrainPlan] | None = None,
    positions: set[int] | None = None,
) -> list[RunSpec]:
    """The suite's runs with each encoder's checkpoint filled in (:func:`resolve_checkpoints`), pretraining
    those still missing, one after another.

    A checkpoint is trained (or resumed) only when absent and some run that uses it is not finished, so a
    rerun skips it. With ``positions`` (indices into the suite's run order: a shard's slice) only the
    checkpoints those runs need are trained.
    """
    console = console or log_console()
    runs, jobs = resolve_checkpoints(suite, registry, out, device, plans)
    for job in jobs:
        name = job.plan.spec.name
        reason = job.skip_reason(runs, out, positions)
        if reason is not None:
            console.print(f"{name}: {reason}", highlight=False)
            continue
        console.print(f"{name}: pretraining {job.plan.config.steps} steps on {job.plan.data} "
                      f"({len(job.plan.source)} videos) into {job.path}", highlight=False)
        run_plan(job.plan, job.path, console=console)
    return runs


def execute_run(
    spec: RunSpec,
    registry: PluginRegistry,
    out: Path,
    on_episode: Callable[[EpisodeRecord], None] = lambda record: None,
    device: str = "cpu",
) -> dict[str, Any]:
    """Train one run and write its ``result.json`` and ``curves.csv``; returns the result document."""
    started = time.perf_counter()
    directory = run_dir(out, spec)
    if directory.exists() and not is_finished(directory):
        clear_interrupted(directory)
    directory.mkdir(parents=True, exist_ok=True)
    ref = spec.encoder
    if (getattr(ref, "checkpoint", None) or getattr(ref, "pretrain", None)) and spec.checkpoint is None:
        raise ValueError(f"run {run_id(spec)}: encoder {ref.name!r} needs its checkpoint; get the runs from "
                         "prepare_checkpoints (offenc-bench run does), not Suite.runs()")
    seed_everything(spec.seed)
    encoder_spec, encoder = build_encoder(registry, spec.encoder, spec.checkpoint)
    head: HeadSpec = registry.get("head", spec.head.name)
    algorithm = registry.get("algorithm", spec.algorithm)

    factory = make_env_factory(registry, spec)
    probe_env = factory(0)
    if spec.encoder.backend == "onnxruntime" and not isinstance(encoder, OnnxRuntimeEncoder):
        # The same frozen weights, exported once per run and run by onnxruntime instead of torch.
        onnx_file = export_encoder(encoder, directory / "encoder.onnx", probe_env.observation_space.shape[0],
                                   metadata={"encoder": spec.encoder.name})
        encoder = load_onnx_encoder(onnx_file)
    shapes = probe_shapes(encoder, tuple(probe_env.observation_space.shape), encoder_spec.observation)
    feature_shape = reduced_shape(head, shapes)
    handed_out = {"probe": probe_env}

    def make_env(index: int) -> Any:
        # The env built for probing is reused as env 0 so no env is constructed twice.
        env = handed_out.pop("probe", None) if index == 0 else None
        return env if env is not None else factory(index)

    job = TrainJob(
        make_env=make_env,
        num_envs=spec.num_envs,
        encoder=encoder.to(device),
        encoder_spec=encoder_spec,
        head=head,
        seed=spec.seed,
        budget=spec.budget,
        options=job_options(spec),
        log_dir=directory / "tensorboard",
        on_episode=on_episode,  # progress only: the episodes are the ones the algorithm returns
        device=device,
        state_file=directory / RESUME_FILE,
    )
    outcome = algorithm.train(job)
    episodes = list(outcome.episodes)  # one owner: TrainResult.episodes
    records, evaluation = [], None
    if outcome.policy is not None:
        records, evaluation = evaluate_policy(spec, registry, outcome.policy, encoder, head,
                                              encoder_spec.trainable, device, encoder_spec.observation)
    probe = None
    # after training: for e2e this probes the encoder the RL loss trained; a state encoder has no probe
    if spec.probe is not None and encoder_spec.observation == "frames":
        size, interval = int(probe_env.observation_space.shape[0]), env_frame_interval(probe_env.metadata)
        probe = probe_encoder(spec, encoder, encoder_spec.trainable, size, Path(out) / PROBE_DIR, interval,
                              head.tap, device=device)
        if spec.probe_in_domain_data is not None:
            # the board's probe is the in-domain one (clips of the RL env itself, split by episode); the
            # transfer probe (held-out videos of unseen looks) rides along under "transfer"
            in_domain = probe_encoder(spec, encoder, encoder_spec.trainable, size, Path(out) / PROBE_DIR,
                                      interval, head.tap, data=spec.probe_in_domain_data, device=device)
            probe = {**in_domain, "kind": "in_domain", "transfer": {**probe, "kind": "transfer"}}
    result = build_result(
        run_id=run_id(spec),
        config=spec.resolved_config(),
        encoder_shapes=shapes,
        feature_shape=feature_shape,
        episodes=episodes,
        env_steps=outcome.env_steps,
        iterations=outcome.iterations,
        wall_time_s=time.perf_counter() - started,
        extra=outcome.extra,
        probe=probe,
        inference_backend=getattr(encoder, "backend", "torch"),
        records=records,
        evaluation=evaluation,
        suite_sha256=file_digest(Path(spec.suite_file), 64) if spec.suite_file else None,
        encoder_checkpoint=spec.checkpoint_id,
        encoder_checkpoint_sha256=file_digest(spec.checkpoint, 64) if spec.checkpoint else None,
        head_tap=head.tap,
        exclude=[rule.model_dump() for rule in spec.exclude],
        control=spec.control,
        resumed_from=outcome.resumed_from,
    )
    write_result(directory, result, episodes)
    shutil.rmtree((directory / RESUME_FILE).parent, ignore_errors=True)  # finished: nothing to resume
    return result


def clear_interrupted(directory: Path) -> None:
    """Ready the folder of an interrupted attempt (killed, Ctrl-C, preempted) for the next one.

    With a resumable state (``resume/state.pt``, which the algorithm saves between iterations) the state
    and the TensorBoard logs stay, so the run continues where it was saved; the logs may then hold the
    iterations after the save twice. Without one the folder starts empty: a killed attempt's partial curve
    and files would sit beside the new ones.
    """
    state = directory / RESUME_FILE
    if not state.is_file():
        shutil.rmtree(directory)
        return
    keep = {state.parent.name, "tensorboard"}
    for entry in directory.iterdir():
        if entry.name not in keep:
            shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()


def probe_encoder(spec: RunSpec, encoder: torch.nn.Module, trainable: bool, image_size: int,
                  cache: Path, frame_interval: float | None = None, tap: str = "fmap",
                  data: str | None = None, device: str | torch.device | None = None) -> dict[str, Any]:
    """The run's linear probe (:func:`offenc_bench.run.probe.run_probe`) of ``tap``, the feature tap its head
    reads (a board of ``avg2d`` heads is not judged by a ``proj`` no head of it reads), on the corpus
    ``data`` (default the suite's ``probe.data``; the in-domain probe passes ``probe.in_domain``).

    A frozen encoder is the same for every head and seed of its entry, so its probe of a tap is computed
    once and cached in ``cache`` under a hash of the encoder entry, its checkpoint, the tap, the probe
    settings and rule, the corpus' fingerprint and the image size; an encoder the RL loss trained (``e2e``)
    is probed every run.
    The entry's ``references`` are the probe's two reference rows for this corpus, image size and width
    (:func:`offenc_bench.run.probe_references.cached_references`, cached in ``cache`` too). Clips take frames
    ``frame_interval`` seconds apart: the env's step, the RL frame stack's time scale.
    """
    from offenc_bench.data import open_source
    from offenc_bench.run.diagnostics import VERSION as DIAGNOSTICS_VERSION
    from offenc_bench.run.probe import PROBE_TARGETS, RESAMPLES, RIDGES, RULE, run_probe
    from offenc_bench.run.probe_references import cached_references, encoder_width

    data = data or spec.probe_data
    fingerprint = open_source(data).fingerprint()
    references = cached_references(data, spec.probe.clips, image_size,
                                   encoder_width(spec.encoder.options, encoder), cache, fingerprint,
                                   steps=spec.probe.supervised_steps, frame_interval=frame_interval,
                                   device=device)
    label = f"encoder {spec.encoder.name}"
    if trainable:
        probe = run_probe(encoder, data, spec.probe.clips, image_size, label=label,
                          frame_interval=frame_interval, targets=spec.probe.targets, taps=[tap])
        _warn_collapse(label, probe, references)
        return {**probe, "references": references}
    # what the encoder's probe depends on: not supervised_steps (that is the reference rows'), but the
    # probe's grid, targets and bootstrap, so a change to them is not served from an old cache file
    key = json.dumps({"encoder": spec.encoder.identity(), "checkpoint": spec.checkpoint_id,
                      "probe": spec.probe.model_dump(exclude={"supervised_steps"}, exclude_none=True), "rule": RULE,
                      "ridges": list(RIDGES), "targets": list(PROBE_TARGETS), "resamples": RESAMPLES,
                      "data": fingerprint, "diagnostics": DIAGNOSTICS_VERSION,
                      "image_size": image_size, "frame_interval": frame_interval, "tap": tap}, sort_keys=True)
    file = cache / f"{file_stem(spec.encoder.name)}-{tap}-{hashlib.sha256(key.encode()).hexdigest()[:12]}.json"
    if file.is_file():
        return {**json.loads(file.read_text()), "references": references}
    # the runs of one entry (other heads, seeds, shards) read this probe: one computes it, the others wait
    with exclusive(file, f"probe {file.name}"):
        if file.is_file():
            return {**json.loads(file.read_text()), "references": references}
        probe = run_probe(encoder, data, spec.probe.clips, image_size, label=label,
                          frame_interval=frame_interval, targets=spec.probe.targets, taps=[tap])
        if spec.checkpoint_id is not None:  # a checkpoint can collapse; an untrained encoder is the floor
            _warn_collapse(label, probe, references)
        write_json_atomic(file, probe)
    return {**probe, "references": references}


def _warn_collapse(label: str, probe: dict[str, Any], references: dict[str, Any]) -> None:
    """One :class:`~offenc_bench.run.probe.ProbeWarning` per feature tap whose diagnostics look collapsed
    (:func:`offenc_bench.results.diagnostics.collapse_warnings`), against the untrained backbone's."""
    import warnings

    from offenc_bench.results.diagnostics import collapse_warnings
    from offenc_bench.run.probe import ProbeWarning

    untrained = (references.get("untrained") or {}).get("diagnostics")
    for line in collapse_warnings(probe.get("diagnostics") or {}, untrained):
        warnings.warn(f"{label} looks collapsed on {probe.get('data')}: {line}", ProbeWarning, stacklevel=2)


def reference_group(spec: RunSpec, registry: PluginRegistry | None = None) -> str | None:
    """Runs with one key read the same probe reference rows (:func:`prepare_probe_references`): one per
    corpus, probe settings, env and backbone width. None for a run without a probe or a control; an entry
    that names no ``width`` (a ``preset``) is built through ``registry`` to read it (None without one)."""
    if spec.probe is None or spec.control:
        return None
    width = spec.encoder.options.get("width")
    if not width:
        if registry is None:
            return None
        width = reference_width(registry, spec.encoder)
    return json.dumps({"probe": spec.probe.model_dump(), "data": spec.probe_data,
                       "width": width, "env": spec.env.model_dump()}, sort_keys=True)


def reference_width(registry: PluginRegistry, ref: PluginRef) -> int:
    """The width of the probe's reference backbone for an encoder entry: its ``width`` option, else the
    resolved width of its encoder built without weights (a ``preset``), else the references' default."""
    from offenc_bench.run.probe_references import encoder_width

    return encoder_width(ref.options, None if ref.options.get("width") else _built_for_width(registry, ref))


def _built_for_width(registry: PluginRegistry, ref: PluginRef) -> torch.nn.Module | None:
    """The entry's encoder built without weights (only its resolved options are read); None for an
    encoder that cannot be built that way (one that needs its checkpoint)."""
    try:
        return build_encoder(registry, ref)[1]
    except Exception:  # noqa: BLE001 - then the run computes its references itself, as before
        return None


def prepare_probe_references(spec: RunSpec, registry: PluginRegistry, out: Path,
                             device: str | torch.device | None = None) -> None:
    """Compute (or find) in ``out/probes`` the probe's reference rows that ``spec``'s run will read, so runs
    started in parallel (the Ray executor) find them cached instead of each training them; the supervised
    reference trains on ``device`` (the runs' device; default the CPU)."""
    from offenc_bench.data import open_source
    from offenc_bench.run.probe_references import cached_references, encoder_width

    env = make_env_factory(registry, spec)(0)
    try:
        image_size, interval = int(env.observation_space.shape[0]), env_frame_interval(env.metadata)
    finally:
        env.close()
    cached_references(spec.probe_data, spec.probe.clips, image_size, encoder_width(spec.encoder.options),
                      Path(out) / PROBE_DIR, open_source(spec.probe_data).fingerprint(),
                      steps=spec.probe.supervised_steps, frame_interval=interval, device=device)


def evaluate_policy(
    spec: RunSpec,
    registry: PluginRegistry,
    policy: Callable[[Any], torch.Tensor],
    encoder: torch.nn.Module,
    head: HeadSpec,
    trainable: bool,
    device: str = "cpu",
    observation: str = "frames",
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Drive the suite's evaluation episodes with the final policy; CARLA route records and the
    ``evaluation`` block of the result (settings, rule, per-episode events, global record)."""
    settings = spec.evaluation
    env_spec = registry.get("env", spec.env.name)
    max_steps = settings.max_steps or UNLIMITED_STEPS

    def make_env() -> Any:
        return env_spec.make(routes=list(spec.routes), max_steps=max_steps, reward=spec.reward,
                             **spec.env.options)

    encoder.eval()  # e2e trains its encoder; evaluation runs it like the frozen ones
    episodes = run_evaluation(
        policy, make_env, encoder, head, [r.route_id for r in spec.routes],
        episodes_per_route=settings.episodes_per_route, from_route_start=settings.start == "route_start",
        seed=spec.seed, trainable_encoder=trainable, device=device, observation=observation,
    )
    by_id = {r.route_id: r for r in spec.routes}
    records = [route_record(e, i, by_id[e.route_id].leaderboard_length, by_id[e.route_id].length)
               for i, e in enumerate(episodes)]
    evaluation = {
        "rule": f"{RULES}; the final policy's mean action, {settings.episodes_per_route} episode(s) per route "
                f"from {'its start' if settings.start == 'route_start' else 'a random spawn'}, "
                f"{'until the route ends' if settings.max_steps is None else f'at most {max_steps} steps'}",
        "settings": settings.model_dump(),
        "episodes": [dataclasses.asdict(e) for e in episodes],
        "global_record": global_record(records),
    }
    return records, evaluation
