"""The Ray executor's overhead: a tiny suite of 4 runs under ``--executor ray --num-cpus 2`` against the
local executor, whole-command wall time (Ray's start and the workers' imports included) and each run's
env steps/s from its result.

Skipped by default (``--benchmark-skip`` in pyproject); run with::

    .venv/bin/python -m pytest tests/benchmarks/test_bench_ray.py --benchmark-only -s
"""

from __future__ import annotations

import json
import statistics
import subprocess
import textwrap
import time
from pathlib import Path

import pytest

from tests.cli_process import cli_command, cli_env

pytest.importorskip("ray")

SUITE = textwrap.dedent("""\
    suite: ray-bench
    routes: {file: routes_training.xml, ids: ["31", "35"]}
    env: {name: highway, options: {image_size: 48}}
    encoders: [{name: random, options: {width: 8}}]
    heads: [avg1d_s, avg2d_s]
    seeds: [0, 1]
    algorithm: {name: ppo, options: {tensorboard: false}}
    num_envs: 4
    budget: {env_steps: 4096}
    evaluation: {max_steps: 50}
    """)


def _timed_run(folder: Path, out: str, *extra: str) -> tuple[float, list[float]]:
    start = time.perf_counter()
    subprocess.run(cli_command("run", "suite.yaml", "--out", out, *extra), cwd=folder, env=cli_env(), check=True,
                   capture_output=True)
    wall = time.perf_counter() - start
    rates = [json.loads(f.read_text())["extra"]["steps_per_s"] for f in (folder / out).glob("*/*/result.json")]
    return wall, rates


def test_ray_executor_overhead_against_local(benchmark, tmp_path):
    (tmp_path / "suite.yaml").write_text(SUITE)
    local_wall, local_rates = _timed_run(tmp_path, "local")
    ray_wall, ray_rates = _timed_run(tmp_path, "ray", "--executor", "ray", "--num-cpus", "2")
    benchmark.extra_info.update({"local_wall_s": round(local_wall, 1), "ray_wall_s": round(ray_wall, 1),
                                 "local_steps_per_s": round(statistics.median(local_rates), 1),
                                 "ray_steps_per_s": round(statistics.median(ray_rates), 1)})
    benchmark.pedantic(lambda: None, rounds=1)
    print(f"\n4 runs: local {local_wall:.1f} s, ray (2 CPUs) {ray_wall:.1f} s: ratio {ray_wall / local_wall:.2f}; "
          f"median env steps/s per run: local {statistics.median(local_rates):.0f}, "
          f"ray {statistics.median(ray_rates):.0f}")
    assert len(local_rates) == len(ray_rates) == 4
