"""Turn one suite entry into a trained agent and its result files.

``check_suite`` builds every encoder, head and the env once before any training starts, so a bad option
fails in seconds with the suite line that caused it. ``execute_run`` then does one run:
seed -> encoder (frozen unless trainable) -> feature shapes -> head -> envs -> algorithm -> results.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from offenc_bench.contracts import CLIP_FRAMES, EncoderSpec, EpisodeRecord, HeadSpec, TrainJob
from offenc_bench.plugins import PluginRegistry
from offenc_bench.results import build_result, write_result
from offenc_bench.rl.seeding import seed_everything
from offenc_bench.runs import run_dir, run_id
from offenc_bench.suite import PluginRef, RunSpec, Suite


def make_env_factory(registry: PluginRegistry, spec: RunSpec) -> Callable[[int], Any]:
    """``factory(index) -> gymnasium.Env`` for the run's env, routes, episode rules and options."""
    env_spec = registry.get("env", spec.env.name)

    def factory(index: int) -> Any:
        return env_spec.make(
            routes=list(spec.routes), max_steps=spec.episode.max_steps, reward=spec.reward, **spec.env.options
        )

    return factory


def build_encoder(registry: PluginRegistry, ref: PluginRef) -> tuple[EncoderSpec, torch.nn.Module]:
    """Build an encoder; a frozen one is put in eval mode with gradients off (the harness's job)."""
    spec: EncoderSpec = registry.get("encoder", ref.name)
    module = spec.build(**ref.options)
    if not isinstance(module, torch.nn.Module):
        raise TypeError(f"encoder {ref.name!r}: build() returned {type(module).__name__}, not a torch.nn.Module")
    if not spec.trainable:
        module.eval().requires_grad_(False)
    return spec, module


def probe_shapes(encoder: torch.nn.Module, frame_shape: tuple[int, ...]) -> dict[str, list[int]]:
    """One forward pass on a zero clip: the shapes of every feature tap, batch axis dropped."""
    height, width, channels = frame_shape
    clips = torch.zeros(1, channels, CLIP_FRAMES, height, width)
    was_training = encoder.training
    encoder.eval()
    with torch.inference_mode():
        taps = encoder(clips)
    encoder.train(was_training)
    missing = {"fmap", "proj"} - set(taps)
    if missing:
        raise ValueError(f"the encoder's output lacks {sorted(missing)}; it must return a mapping with fmap and proj")
    return {name: list(t.shape[1:]) for name, t in taps.items()}


def reduced_shape(head: HeadSpec, shapes: dict[str, list[int]]) -> tuple[int, ...]:
    """The shape ``head.reduce`` makes of taps with ``shapes`` (batch axis dropped)."""
    taps = {name: torch.zeros(1, *shape) for name, shape in shapes.items()}
    return tuple(head.reduce(taps).shape[1:])


def check_suite(suite: Suite, registry: PluginRegistry) -> dict[str, Any]:
    """Build the env once, every encoder and every head on every encoder's features.

    Returns what it found (frame shape, per-encoder shapes, per-pair feature shapes) and raises the
    suite's :class:`~offenc_bench.suite.SuiteError` naming the field of the first problem.
    """
    spec = suite.runs()[0]
    try:
        env = make_env_factory(registry, spec)(0)
        frame_shape = tuple(env.observation_space.shape)
        env.close()
    except (ValueError, TypeError) as err:
        raise suite.error(("env", "options"), str(err)) from None
    algorithm = registry.get("algorithm", spec.algorithm)
    if algorithm.validate is not None:
        try:
            algorithm.validate(spec.algorithm_options)
        except (ValueError, TypeError) as err:
            raise suite.error(("algorithm", "options"), str(err)) from None
    found: dict[str, Any] = {"frame_shape": list(frame_shape), "encoders": {}, "features": {}}
    for i, ref in enumerate(suite.config.encoders):
        try:
            _, encoder = build_encoder(registry, ref)
            shapes = probe_shapes(encoder, frame_shape)
        except (ValueError, TypeError, RuntimeError) as err:
            raise suite.error(("encoders", i), f"encoder {ref.name!r} with options {ref.options}: {err}") from None
        found["encoders"][ref.name] = shapes
        for j, head_ref in enumerate(suite.config.heads):
            head: HeadSpec = registry.get("head", head_ref.name)
            try:
                shape = reduced_shape(head, shapes)
                head.build(shape, 1)
            except (ValueError, TypeError, RuntimeError) as err:
                raise suite.error(
                    ("heads", j), f"head {head_ref.name!r} on encoder {ref.name!r} features {shapes}: {err}"
                ) from None
            found["features"][f"{ref.name}/{head_ref.name}"] = list(shape)
    return found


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
    directory.mkdir(parents=True, exist_ok=True)
    seed_everything(spec.seed)
    encoder_spec, encoder = build_encoder(registry, spec.encoder)
    head: HeadSpec = registry.get("head", spec.head.name)
    algorithm = registry.get("algorithm", spec.algorithm)

    factory = make_env_factory(registry, spec)
    probe_env = factory(0)
    shapes = probe_shapes(encoder, tuple(probe_env.observation_space.shape))
    feature_shape = reduced_shape(head, shapes)
    handed_out = {"probe": probe_env}

    def make_env(index: int) -> Any:
        # The env built for probing is reused as env 0 so no env is constructed twice.
        env = handed_out.pop("probe", None) if index == 0 else None
        return env if env is not None else factory(index)

    episodes: list[EpisodeRecord] = []

    def record(episode: EpisodeRecord) -> None:
        episodes.append(episode)
        on_episode(episode)

    job = TrainJob(
        make_env=make_env,
        num_envs=spec.num_envs,
        encoder=encoder.to(device),
        encoder_spec=encoder_spec,
        head=head,
        seed=spec.seed,
        budget=spec.budget,
        options=dict(spec.algorithm_options),
        log_dir=directory / "tensorboard",
        on_episode=record,
        device=device,
    )
    outcome = algorithm.train(job)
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
    )
    write_result(directory, result, episodes)
    return result
