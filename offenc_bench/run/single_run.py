"""One run, from its spec to its result files:
seed -> encoder (frozen unless trainable; from its checkpoint) -> feature shapes -> head -> envs ->
algorithm -> evaluation drives (CARLA route records) -> probe -> ``result.json`` and ``curves.csv``.

Before it: :func:`offenc_bench.run.preflight.check_suite` checks the whole suite and
:func:`offenc_bench.run.pretraining.prepare_checkpoints` pretrains the checkpoints the runs need."""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from offenc_bench.contracts import EpisodeRecord, HeadSpec, TrainJob
from offenc_bench.data.frame_rate import env_frame_interval
from offenc_bench.plugins import PluginRegistry
from offenc_bench.pretrain.checkpoints import file_digest
from offenc_bench.pretrain.onnx_io import OnnxRuntimeEncoder, export_encoder, load_onnx_encoder
from offenc_bench.results.document import build_result, write_result
from offenc_bench.rl.seeding import seed_everything
from offenc_bench.run.components import (
    build_encoder,
    job_options,
    make_env_factory,
    probe_shapes,
    reduced_shape,
)
from offenc_bench.run.identity import RESUME_FILE, is_finished, run_dir, run_id
from offenc_bench.run.probe.cached import PROBE_DIR, probe_encoder
from offenc_bench.run.scoring.evaluate import evaluate_policy
from offenc_bench.suite.runs import RunSpec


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
        role=spec.role,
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
