"""Evaluation episodes: the trained policy drives each route, as the CARLA leaderboard drives its routes.

After training, the harness runs the final policy (its mean action, no exploration noise) for
``episodes_per_route`` episodes on every route of the suite, each from the route's beginning unless the
suite says ``start: random`` (the training spawn), until a collision ends it, the route ends or
``max_steps`` pass (None: no step limit but the route's end). Traffic differs between repetitions and
is the same for every entry with the same run seed (evaluation env seeds are fixed by the run seed, apart
from the training seeds), so entries are compared on the same scenarios.

Each episode becomes one CARLA leaderboard 1.0 route record (:mod:`offenc_bench.run.scoring.carla_scores`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import torch

from offenc_bench.contracts import HeadSpec
from offenc_bench.rl.seeding import ENV_SEED_STRIDE
from offenc_bench.rl.vecenv import EncodedVecEnv

#: Evaluation env ``i`` of a run with seed ``s`` resets with seed ``EVAL_SEED_BASE + s * stride + i``:
#: never a training env's seed (those are below ``EVAL_SEED_BASE`` for run seeds under 1000).
EVAL_SEED_BASE = 1_000_000

#: The step limit of an evaluation with ``max_steps: null``: far beyond the longest packaged route.
UNLIMITED_STEPS = 20_000


@dataclass
class EvaluationEpisode:
    """One evaluation episode: where it ran, how it ended, and its per-step events.

    ``events`` lists ``{"step", "kind", "with", "distance_m", "route_completion"}`` for every lane
    invasion (``kind="lane_invasion"``, ``count`` of markings crossed) and collision (``with`` the
    env's ``collision_with``: vehicle, layout, pedestrian, or None when the env does not say).
    """

    route_id: str
    repetition: int
    steps: int
    reward: float
    terminated: bool
    route_completion: float
    distance_m: float
    outside_lanes_m: float | None
    events: list[dict[str, Any]] = field(default_factory=list)

    @property
    def lane_invasions(self) -> int:
        return sum(e.get("count", 1) for e in self.events if e["kind"] == "lane_invasion")

    @property
    def collisions(self) -> int:
        return sum(1 for e in self.events if e["kind"] == "collision")


def _event_log(step: int, info: dict[str, Any]) -> list[dict[str, Any]]:
    where = {"step": step, "distance_m": round(float(info.get("distance_m", 0.0)), 2),
             "route_completion": round(float(info.get("route_completion", 0.0)), 5)}
    events = []
    if int(info.get("lane_invasion", 0)):
        events.append({"kind": "lane_invasion", "count": int(info["lane_invasion"]), **where})
    if int(info.get("collision", 0)):
        events.append({"kind": "collision", "with": info.get("collision_with"), **where})
    return events


def run_evaluation(
    policy: Callable[[Any], torch.Tensor],
    make_env: Callable[[], gym.Env],
    encoder: torch.nn.Module,
    head: HeadSpec,
    route_ids: Sequence[str],
    *,
    episodes_per_route: int = 1,
    from_route_start: bool = True,
    seed: int = 0,
    trainable_encoder: bool = False,
    device: str = "cpu",
    observation: str = "frames",
) -> list[EvaluationEpisode]:
    """Drive ``episodes_per_route`` episodes per route with ``policy``, all envs batched in one adapter.

    Args:
        policy: ``policy(obs) -> actions`` (:attr:`offenc_bench.contracts.TrainResult.policy`).
        make_env: builds one env with the evaluation's ``max_steps``.
        encoder, head, trainable_encoder, observation: as for training
            (:class:`~offenc_bench.rl.vecenv.EncodedVecEnv`).
        route_ids: the routes to drive, in order; the result keeps that order, repetitions innermost.
        from_route_start: spawn at the route's beginning (``reset(options={"spawn_s": 0})``), else at the
            env's random training spawn.
        seed: the run seed, which fixes the evaluation envs' seeds.

    An env that finished its episode keeps being stepped (the adapter resets it) until all have finished;
    only each env's first episode counts.
    """
    if episodes_per_route < 1:
        raise ValueError(f"episodes_per_route must be >= 1, got {episodes_per_route}")
    jobs = [(str(route_id), k) for route_id in route_ids for k in range(episodes_per_route)]
    options = [{"route_id": route_id, **({"spawn_s": 0.0} if from_route_start else {})} for route_id, _ in jobs]
    seeds = [EVAL_SEED_BASE + seed * ENV_SEED_STRIDE + i for i in range(len(jobs))]
    envs = [make_env() for _ in jobs]
    venv = EncodedVecEnv(envs, encoder, head, trainable_encoder=trainable_encoder, seeds=seeds, device=device,
                         reset_options=options, observation=observation)
    episodes: list[EvaluationEpisode | None] = [None] * len(jobs)
    events: list[list[dict[str, Any]]] = [[] for _ in jobs]
    steps = [0] * len(jobs)
    obs = venv.get_observations()
    try:
        with torch.inference_mode():
            while any(e is None for e in episodes):
                seen = len(venv.episodes)
                obs, _, _, _ = venv.step(policy(obs))
                infos = venv.step_infos()
                for i in range(len(jobs)):
                    if episodes[i] is None:
                        steps[i] += 1
                        events[i].extend(_event_log(steps[i], infos[i]))
                for record, info, i in venv.finished_since(seen):
                    if episodes[i] is not None:
                        continue
                    route_id, repetition = jobs[i]
                    outside = info.get("outside_lanes_m")
                    episodes[i] = EvaluationEpisode(
                        route_id=route_id, repetition=repetition, steps=record.steps, reward=record.reward,
                        terminated=bool(record.collisions), route_completion=float(info.get("route_completion", 0.0)),
                        distance_m=float(info.get("distance_m", 0.0)),
                        outside_lanes_m=None if outside is None else float(outside), events=events[i],
                    )
    finally:
        venv.close()
    return [e for e in episodes if e is not None]
