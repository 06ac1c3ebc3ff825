"""The overlapped pipeline (rl/env_worker.py): same episodes as the sequential one, clean worker shutdown.

``pipeline="overlapped"`` steps and encodes the last envs in a forked worker; for a fixed seed it must give
exactly what ``pipeline="sequential"`` (the original path) gives: observations, rewards, dones and the
episode records.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch
from offenc_bench_plugins.algorithms import ppo
from test_ppo import make_job
from test_vecenv import FLAT_HEAD, ColumnEncoder, LaneToyEnv, TinyConvEncoder

from offenc_bench import Budget, RewardCoefficients
from offenc_bench.plugins import build_registry
from offenc_bench.rl.env_worker import EnvWorkerError, fork_available
from offenc_bench.rl.vecenv import EncodedVecEnv
from offenc_bench.suite.routes import load_routes, packaged_route_file


def toy_vec(pipeline: str, n: int = 5, envs=None, **kw) -> EncodedVecEnv:
    envs = envs or [LaneToyEnv(max_steps=15, noise=0.3) for _ in range(n)]
    return EncodedVecEnv(envs, TinyConvEncoder(), FLAT_HEAD, seeds=list(range(len(envs))), pipeline=pipeline, **kw)


def drive(vec: EncodedVecEnv, steps: int) -> list:
    rng = np.random.default_rng(0)
    out = [vec.get_observations()["policy"].clone()]
    for _ in range(steps):
        actions = torch.from_numpy(rng.uniform(-1.5, 1.5, (vec.num_envs, 1)).astype(np.float32))
        obs, rew, done, extras = vec.step(actions)
        out += [obs["policy"].clone(), rew.clone(), done.clone(), extras["time_outs"].clone()]
    return out


@pytest.mark.parametrize("worker_envs", [2, 3])
def test_overlapped_gives_the_same_steps_and_episodes_as_sequential(worker_envs):
    results = {}
    for pipeline in ("sequential", "overlapped"):
        kw = {"worker_envs": worker_envs} if pipeline == "overlapped" else {}
        torch.manual_seed(0)  # the same encoder weights (the worker gets them when it is forked)
        vec = toy_vec(pipeline, **kw)
        try:
            results[pipeline] = (drive(vec, 40), list(vec.episodes), vec.episode_envs, vec.total_steps,
                                 [dict(i) for i in vec.last_infos], vec.episode_length_buf.clone())
        finally:
            vec.close()
    (seq, seq_eps, *seq_rest), (ovl, ovl_eps, *ovl_rest) = results["sequential"], results["overlapped"]
    assert len(seq_eps) > 5 and ovl_eps == seq_eps
    assert all(torch.equal(a, b) for a, b in zip(seq, ovl, strict=True))
    assert str(seq_rest) == str(ovl_rest)


def test_ppo_on_highway_gives_the_same_episodes_with_either_pipeline(tmp_path):
    """Two PPO iterations on the real highway env and the random encoder at tiny sizes, old vs new."""
    registry = build_registry()
    routes = load_routes(packaged_route_file())
    env_spec = registry.get("env", "highway")
    episodes = {}
    for pipeline in ("sequential", "overlapped"):
        job, records = make_job(tmp_path / pipeline, num_envs=4, budget=Budget(env_steps=2 * 4 * 32),
                                options={"pipeline": pipeline})
        job.make_env = lambda i: env_spec.make(routes=[routes["31"]], max_steps=20, reward=RewardCoefficients(),
                                               image_size=32, max_steer=0.35)
        torch.manual_seed(0)
        job.encoder = registry.get("encoder", "random").build(width=4)
        job.head = registry.get("head", "avg1d_s")
        threads = torch.get_num_threads()
        result = ppo.train(job)
        assert torch.get_num_threads() == threads  # restored on close
        assert result.extra["pipeline"] == pipeline and result.iterations == 2
        episodes[pipeline] = [(r.reward, r.steps, r.lane_invasions, r.collisions, r.route_id) for r in records]
    assert len(episodes["sequential"]) >= 8
    assert episodes["overlapped"] == episodes["sequential"]


def test_auto_measures_frozen_cpu_runs_once_and_keeps_e2e_sequential(tmp_path, monkeypatch):
    from offenc_bench.rl import pipeline_choice

    monkeypatch.setenv(pipeline_choice.CACHE_ENV_VAR, str(tmp_path / "cache"))
    job, _ = make_job(tmp_path, num_envs=4, budget=Budget(env_steps=4 * 32))
    first = ppo.train(job)  # measured here, then cached
    rates = first.extra["pipeline_rates"]
    assert set(rates) == {"sequential", "overlapped"} and min(rates.values()) > 0
    assert first.extra["pipeline"] == max(rates, key=rates.get)  # the faster one here
    sequential, _ = make_job(tmp_path, num_envs=4, budget=Budget(env_steps=4 * 32), options={"pipeline": "sequential"})
    cached = ppo.train(make_job(tmp_path, num_envs=4, budget=Budget(env_steps=4 * 32))[0])
    # measuring draws nothing the run draws: the measured, the cached and a sequential run are one run
    assert first.episodes == ppo.train(sequential).episodes == cached.episodes
    kept = json.loads((tmp_path / "cache" / "pipelines.json").read_text())
    assert len(kept) == 1 and next(iter(kept.values()))["rates"] == {k: round(v, 1) for k, v in rates.items()}
    job, _ = make_job(tmp_path, num_envs=4, budget=Budget(env_steps=4 * 32), e2e=True)
    assert ppo.train(job).extra["pipeline"] == "sequential"
    monkeypatch.setenv(ppo.PIPELINE_ENV_VAR, "sequential")
    job, _ = make_job(tmp_path, num_envs=4, budget=Budget(env_steps=4 * 32))
    assert ppo.train(job).extra["pipeline"] == "sequential"
    monkeypatch.setenv(ppo.PIPELINE_ENV_VAR, "fast")
    with pytest.raises(ValueError, match=r"\$OFFENC_BENCH_PIPELINE must be one of 'auto', 'sequential', 'overlapped', got 'fast'"):
        ppo.train(make_job(tmp_path, num_envs=4)[0])
    with pytest.raises(ValueError, match="ppo option 'pipeline' must be one of 'auto', 'sequential', 'overlapped' or null, got 'threads'"):
        ppo.resolve_options({"pipeline": "threads"})


def test_close_ends_the_worker_and_closes_its_envs():
    vec = toy_vec("overlapped", n=4)
    process = vec.worker_processes()[0]
    assert process.is_alive()
    drive(vec, 3)
    vec.close()
    assert not process.is_alive() and process.exitcode == 0
    vec.close()  # idempotent


class FailingEnv(LaneToyEnv):
    def step(self, action):
        if self.t == 2:
            raise RuntimeError("wheel fell off")
        return super().step(action)


def test_an_exception_in_the_worker_is_raised_with_its_traceback_and_close_still_works():
    envs = [LaneToyEnv(), LaneToyEnv(), LaneToyEnv(), FailingEnv()]
    vec = toy_vec("overlapped", envs=envs)
    process = vec.worker_processes()[0]
    with pytest.raises(EnvWorkerError, match="wheel fell off") as info:
        drive(vec, 5)
    assert "worker traceback" in str(info.value) and "in step" in str(info.value)
    with pytest.raises(EnvWorkerError, match="previous step failed"):
        drive(vec, 1)
    vec.close()
    assert not process.is_alive()


def test_an_exception_in_the_main_group_leaves_a_worker_that_close_ends():
    envs = [FailingEnv(), LaneToyEnv(), LaneToyEnv(), LaneToyEnv()]
    vec = toy_vec("overlapped", envs=envs)
    process = vec.worker_processes()[0]
    with pytest.raises(RuntimeError, match="wheel fell off"):
        drive(vec, 5)
    vec.close()
    assert not process.is_alive()


def test_a_dead_worker_is_a_clear_error():
    vec = toy_vec("overlapped", n=4)
    vec.worker_processes()[0].kill()
    vec.worker_processes()[0].join()
    with pytest.raises(EnvWorkerError, match=r"the env worker \(pid \d+\) was killed by SIGKILL \(the system's "
                                              "out-of-memory killer sends it"):
        drive(vec, 1)
    vec.close()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"pipeline": "threads"}, "pipeline must be one of sequential, overlapped"),
        ({"pipeline": "overlapped", "n": 3}, "3 envs"),
        ({"pipeline": "overlapped", "trainable_encoder": True}, "the encoder is trainable"),
        ({"pipeline": "overlapped", "worker_envs": 1}, r"worker_envs must be an integer in \[2, 3\]"),
        ({"pipeline": "overlapped", "threads": 0}, "threads must be a positive integer"),
    ],
)
def test_pipelines_that_cannot_run_are_refused_clearly(kwargs, message):
    n = kwargs.pop("n", 5)
    with pytest.raises(ValueError, match=message):
        EncodedVecEnv([LaneToyEnv() for _ in range(n)], ColumnEncoder(), FLAT_HEAD, **kwargs)


@pytest.mark.parametrize("workers", [1, 2, 5])
def test_env_workers_give_the_same_steps_and_episodes_as_in_process_stepping(workers):
    results = {}
    for count in (0, workers):
        torch.manual_seed(0)
        vec = toy_vec("sequential", env_workers=count)
        try:
            if count:
                assert len(vec.worker_processes()) == count and all(p.is_alive() for p in vec.worker_processes())
            results[count] = (drive(vec, 40), list(vec.episodes), vec.episode_envs, vec.total_steps,
                              [dict(i) for i in vec.last_infos])
        finally:
            vec.close()
    (seq, seq_eps, *seq_rest), (sub, sub_eps, *sub_rest) = results[0], results[workers]
    assert len(seq_eps) > 5 and sub_eps == seq_eps
    assert all(torch.equal(a, b) for a, b in zip(seq, sub, strict=True))
    assert str(seq_rest) == str(sub_rest)


def test_env_workers_are_checked_and_end_with_close():
    with pytest.raises(ValueError, match=r"env_workers must be an integer in \[0, 5\]"):
        toy_vec("sequential", env_workers=6)
    with pytest.raises(ValueError, match="use pipeline 'sequential' with env_workers"):
        toy_vec("overlapped", n=4, env_workers=2)
    vec = toy_vec("sequential", env_workers=2)
    processes = vec.worker_processes()
    drive(vec, 2)
    vec.close()
    assert not any(p.is_alive() for p in processes)


def test_ppo_on_highway_gives_the_same_episodes_with_env_workers(tmp_path):
    registry = build_registry()
    routes = load_routes(packaged_route_file())
    env_spec = registry.get("env", "highway")
    episodes = {}
    for workers in (0, 2):
        job, records = make_job(tmp_path / str(workers), num_envs=4, budget=Budget(env_steps=2 * 4 * 32),
                                options={"pipeline": "sequential", "env_workers": workers})
        job.make_env = lambda i: env_spec.make(routes=[routes["31"]], max_steps=20, reward=RewardCoefficients(),
                                               image_size=32, max_steer=0.35)
        torch.manual_seed(0)
        job.encoder = registry.get("encoder", "random").build(width=4)
        job.head = registry.get("head", "avg1d_s")
        result = ppo.train(job)
        assert result.extra["env_workers"] == workers
        episodes[workers] = [(r.reward, r.steps, r.lane_invasions, r.collisions, r.route_id) for r in records]
    assert len(episodes[0]) >= 8 and episodes[2] == episodes[0]


@pytest.mark.skipif(not fork_available(), reason="the env workers need fork")
@pytest.mark.parametrize("kwargs", [{"pipeline": "overlapped"}, {"pipeline": "sequential", "env_workers": 2}])
def test_a_worker_outlives_a_sigterm_to_the_process_group_so_the_run_can_save(kwargs):
    """A preemption's SIGTERM reaches every process of the group; the main process finishes its iteration
    and saves, so the workers it steps through must still answer (they end when it closes them)."""
    import os
    import signal

    vec = toy_vec(**kwargs)
    try:
        drive(vec, 2)
        for process in vec.worker_processes():
            os.kill(process.pid, signal.SIGTERM)
        time.sleep(0.5)
        assert all(p.is_alive() for p in vec.worker_processes())
        drive(vec, 3)  # still stepping
        processes = vec.worker_processes()
    finally:
        vec.close()
    assert not any(p.is_alive() for p in processes)
