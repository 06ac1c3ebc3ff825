"""Synthetic run results for report tests, written by the real writer (``offenc_bench.results.document``).

Schema 2 (what ``offenc-bench run`` writes now) goes through ``write_result`` with evaluation records;
schema 1 is the same document without records, evaluation and digest, as the previous version wrote it.

Each run's curve comes from a policy whose quality rises with training at an encoder- and head-specific
rate, so reports over them have a known order (a larger ``skill`` learns faster and ends higher). The
episodes are what the env reports: integer lane invasions and collisions, reward = -2 x invasions - 30 x
collision, steps 400 unless a collision ended the episode earlier.
"""

from __future__ import annotations

import zlib
from pathlib import Path
from typing import Any

import numpy as np

from offenc_bench.contracts import EpisodeRecord
from offenc_bench.results.checks import V2_ONLY_FIELDS
from offenc_bench.results.document import build_result, write_curves, write_result
from offenc_bench.run.identity import RESULT_FILE, write_json_atomic

ROUTES = ("31", "35", "46")
SKILL = {"e2e": 0.55, "random": 0.25, "moco": 0.8, "byol": 0.7, "state": 1.0}
HEAD_SKILL = {"avg2d_s": 1.0, "avg1d_s": 0.75, "pro1d_s": 0.6, "fc_s": 1.0}


def make_episodes(skill: float, count: int, seed: int) -> list[EpisodeRecord]:
    """``count`` training episodes of a policy whose quality rises to ``skill`` (0..1)."""
    rng = np.random.default_rng(seed)
    episodes = []
    for index in range(count):
        quality = skill * (1.0 - np.exp(-index / (0.3 * count)))
        collided = int(rng.random() < 0.9 * (1.0 - quality))
        invasions = int(rng.poisson(6.0 * (1.0 - quality)))
        steps = int(rng.integers(20, 400)) if collided else 400
        episodes.append(
            EpisodeRecord(
                episode=index,
                route_id=ROUTES[index % len(ROUTES)],
                reward=-2.0 * invasions - 30.0 * collided,
                steps=steps,
                lane_invasions=invasions,
                collisions=collided,
            )
        )
    return episodes


def config(
    suite: str,
    encoder: str,
    head: str,
    seed: int,
    image_size: int = 32,
    encoder_options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """A resolved run config shaped like the harness writes it."""
    return {
        "suite": suite,
        "encoder": {
            "name": encoder,
            "options": encoder_options if encoder_options is not None else {"width": 8},
        },
        "head": {"name": head, "options": {}},
        "seed": seed,
        "env": {"name": "highway", "options": {"image_size": image_size}},
        "routes": {"file": "routes_training.xml", "ids": list(ROUTES)},
        "episode": {"max_steps": 400, "reward": {"lane_invasion": -2.0, "collision": -30.0}},
        "algorithm": {"name": "ppo", "options": {"learning_rate": 1e-3, "device": None}},
        "num_envs": 2,
        "budget": {"episodes": None, "env_steps": 1280},
    }


def records(skill: float, seed: int) -> list[dict[str, Any]]:
    """Schema-2 evaluation records (CARLA leaderboard 1.0 vocabulary), one per route."""
    rng = np.random.default_rng(1000 + seed)
    out = []
    for index, route in enumerate(ROUTES):
        completion = float(np.clip(100 * skill + rng.normal(0, 8), 0, 100))
        penalty = float(np.clip(0.6 ** rng.poisson(3 * (1 - skill)), 0, 1))
        out.append(
            {
                "index": index,
                "route_id": f"RouteScenario_{route}",
                "repetition": 0,
                "status": "Completed" if completion >= 99.9 else "Failed - Agent collided",
                "infractions": {
                    "collisions_vehicle": [],
                    "collisions_layout": [],
                    "collisions_pedestrian": [],
                    "outside_route_lanes": [],
                    "lane_invasions": [],
                },
                "scores": {
                    "score_route": completion,
                    "score_penalty": penalty,
                    "score_composed": completion * penalty,
                },
                "meta": {"duration_game": 20.0, "route_length": 300.0},
            }
        )
    return out


def probe(skill: float) -> dict[str, Any]:
    """A ``probe`` entry shaped like :func:`offenc_bench.run.probe.linear.run_probe` writes it."""
    return {
        "rule": "synthetic",
        "data": "synthetic",
        "clips": {"train": 64, "val": 16},
        "r2": {
            tap: {
                "ridge": 1.0,
                "lateral_offset": round(skill * scale, 4),
                "heading_error": round(skill * scale * 0.8, 4),
                "gap_ahead": round(skill * 0.3, 4),
            }
            for tap, scale in (("proj", 0.7), ("fmap", 0.9))
        },
    }


def write_run(
    root: Path,
    suite: str,
    encoder: str,
    head: str,
    seed: int,
    *,
    episodes: int = 90,
    schema: int = 1,
    with_probe: bool = False,
    image_size: int = 32,
    encoder_options: dict[str, Any] | None = None,
    curves_of: tuple[str, str] | None = None,
    exclude: list[dict[str, str]] | None = None,
    control: bool = False,
    role: str | None = None,
    config_extra: dict[str, Any] | None = None,
    weights: str | None = None,
) -> Path:
    """Write one run directory ``root/<suite>/<encoder>-<head>-s<seed>`` with the real writer.

    ``curves_of=(encoder, head)`` gives it exactly the episodes that entry's run of this seed gets;
    ``config_extra`` adds keys to its resolved config (e.g. ``head_algorithm_options``); ``weights`` is the
    SHA-256 of the encoder checkpoint it records having loaded.
    """
    skill = SKILL.get(encoder, 0.5) * HEAD_SKILL.get(head, 0.8)
    run_id = f"{encoder}-{head}-s{seed}"
    directory = root / suite / run_id
    cfg = {**config(suite, encoder, head, seed, image_size, encoder_options), **(config_extra or {})}
    source = curves_of or (encoder, head)
    history = make_episodes(SKILL.get(source[0], 0.5) * HEAD_SKILL.get(source[1], 0.8), episodes,
                            seed=zlib.crc32(f"{source[0]}-{source[1]}-s{seed}".encode()))
    result = build_result(
        run_id=run_id,
        config=cfg,
        encoder_shapes={"fmap": [64, 1, 2, 2], "proj": [128]},
        feature_shape=[64],
        episodes=history,
        env_steps=sum(e.steps for e in history),
        iterations=10,
        wall_time_s=1.0,
        probe=probe(skill) if with_probe else None,
        records=records(skill, seed) if schema == 2 else (),
        exclude=exclude or (),
        control=control,
        role=role,
        encoder_checkpoint_sha256=weights,
    )
    if schema == 2:
        write_result(directory, result, history)
    else:  # a result as version 1 wrote it: none of the fields version 2 added (records, digest, ...)
        for key in V2_ONLY_FIELDS:
            result.pop(key, None)
        result["schema_version"] = 1
        write_curves(directory, history)
        write_json_atomic(directory / RESULT_FILE, result)
    return directory


def write_matrix(
    root: Path,
    suite: str = "synthetic",
    encoders=("e2e", "random", "moco"),
    heads=("avg2d_s", "avg1d_s", "pro1d_s"),
    seeds=(0, 1, 2),
    **options: Any,
) -> list[Path]:
    """Every encoder x head x seed of a suite."""
    return [write_run(root, suite, e, h, s, **options) for e in encoders for h in heads for s in seeds]
