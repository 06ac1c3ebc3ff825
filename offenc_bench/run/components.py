"""The parts of a run, built from the plugin registry and a run spec: the env factory, the encoder (frozen
in eval mode unless the RL loss trains it), the shapes of its feature taps, the shape a head reduces them
to, the algorithm's job options, and the env's step (the frame interval every clip shares)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from offenc_bench.contracts import CLIP_FRAMES, STATE_KEYS, EncoderSpec, HeadSpec
from offenc_bench.data.frame_rate import env_frame_interval
from offenc_bench.plugins import PluginRegistry
from offenc_bench.run.taps import check_taps
from offenc_bench.suite.runs import RunSpec, Suite
from offenc_bench.suite.schema import PluginRef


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
                remember_frame_interval(suite, env)
            finally:
                env.close()
        except (ValueError, TypeError) as err:
            raise suite.error(("env", "options"), str(err)) from None
    return _FRAME_INTERVALS[key]


def _env_key(suite: Suite) -> str:
    return json.dumps([suite.config.env.model_dump(), str(suite.route_file), suite.config.routes.ids], sort_keys=True)


def remember_frame_interval(suite: Suite, env: Any) -> None:
    """Cache the step of ``env``, an env built from the suite's env config (see :func:`suite_frame_interval`)."""
    _FRAME_INTERVALS[_env_key(suite)] = env_frame_interval(env.metadata, f"env {suite.config.env.name!r}")
