"""A contact sheet of ``bullet`` env frames: several routes (columns) under several appearances (rows).

``docs/bullet-frames.png`` is made by::

    .venv/bin/python -m offenc_bench_plugins.envs.bullet.sheet docs/bullet-frames.png

Row 1 is the default look (what RL sees with ``randomize_appearance=0``), the other rows are looks drawn
by :func:`~offenc_bench_plugins.envs.bullet.look.sample_appearance`; every column is one place on a
packaged CARLA route, reached by a pure-pursuit lane keeper (:func:`pure_pursuit`) with traffic on.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from offenc_bench.plugin_utils import Route, load_routes, packaged_route_file
from offenc_bench_plugins.envs.bullet import BulletDrivingEnv
from offenc_bench_plugins.envs.bullet.look import Appearance, sample_appearance

#: (route file, route id, reset seed) of each column.
SPOTS = (
    ("routes_training.xml", "31", 0),
    ("routes_training.xml", "35", 1),
    ("routes_training.xml", "46", 2),
    ("routes_devtest.xml", "0", 3),
    ("routes_devtest.xml", "2", 4),
)
LOOK_SEEDS = (1, 2, 3)


def pure_pursuit(env: BulletDrivingEnv, lookahead: float = 8.0) -> np.ndarray:
    """Steer towards the centre of the ego's lane ``lookahead`` metres ahead (privileged state)."""
    ego, layout = env.ego, env.layout
    offset = float(layout.lane_offsets[layout.lane_at(ego.d)])
    tx, ty = env.geometry.position(ego.s + lookahead, offset)
    dx, dy = tx - ego.position[0], ty - ego.position[1]
    c, s = math.cos(ego.heading), math.sin(ego.heading)
    forward, left = dx * c + dy * s, -dx * s + dy * c
    curvature = 2 * left / max(forward * forward + left * left, 1e-6)
    # The bicycle model: heading rate = v sin(beta) / (L/2), beta = atan(tan(steer) / 2).
    beta = math.asin(max(-1.0, min(1.0, curvature * ego.LENGTH / 2)))
    return np.array([np.clip(math.atan(2 * math.tan(beta)) / ego.max_steer, -1, 1)], np.float32)


def contact_sheet(size: int = 128, steps: int = 30) -> np.ndarray:
    """The sheet ``(rows * size, columns * size, 3)`` uint8."""
    files: dict[str, dict[str, Route]] = {}
    looks = [Appearance()] + [sample_appearance(np.random.default_rng(seed)) for seed in LOOK_SEEDS]
    rows = []
    for look in looks:
        row = []
        for file, route_id, seed in SPOTS:
            routes = files.setdefault(file, load_routes(packaged_route_file(file)))
            env = BulletDrivingEnv(routes=[routes[route_id]], image_size=size, appearance=look, traffic=2.0)
            frame, _ = env.reset(seed=seed)
            for _ in range(steps):
                frame, _, terminated, truncated, _ = env.step(pure_pursuit(env))
                if terminated or truncated:
                    break
            env.close()
            row.append(frame)
        rows.append(np.concatenate(row, axis=1))
    return np.concatenate(rows, axis=0)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="PNG file to write")
    parser.add_argument("--size", type=int, default=128, help="frame size (px)")
    args = parser.parse_args(argv)
    from PIL import Image

    args.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(contact_sheet(args.size)).save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
