"""The evaluation of a run's final policy: drive the suite's evaluation episodes
(:func:`offenc_bench.run.scoring.evaluation.run_evaluation`) and turn them into CARLA leaderboard 1.0 route
records and the ``evaluation`` block of the result (settings, rule, per-episode events, global record)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import torch

from offenc_bench.contracts import HeadSpec
from offenc_bench.plugins import PluginRegistry
from offenc_bench.run.scoring.carla_scores import RULES, global_record, route_record
from offenc_bench.run.scoring.evaluation import UNLIMITED_STEPS, run_evaluation
from offenc_bench.suite.runs import RunSpec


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
