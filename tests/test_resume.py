"""Runs that survive preemption: the env adapter and PPO save a resumable state between iterations, and a
run continued from it gives the episodes an uninterrupted run gives (rl/resume.py)."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest
import torch
from offenc_bench_plugins.algorithms import ppo
from test_ppo import make_job
from test_vecenv import IDENTITY_HEAD, IdentityEncoder, LaneToyEnv, TinyConvEncoder

from offenc_bench import Budget
from offenc_bench.rl.env_worker import fork_available
from offenc_bench.rl.resume import ResumeMismatch, load_state, save_state
from offenc_bench.rl.vecenv import EncodedVecEnv


class ReplayableToyEnv(LaneToyEnv):
    """The lane toy without its reset counter in the frame: everything it shows comes from its
    ``np_random`` and the actions, as the env contract asks."""

    def _frame(self) -> np.ndarray:
        frame = super()._frame()
        frame[0, 0, 1] = 0
        return frame


def _vec(env_class=ReplayableToyEnv, n=4, resume=None, **kwargs) -> EncodedVecEnv:
    envs = [env_class(max_steps=12, noise=0.3) for _ in range(n)]
    return EncodedVecEnv(envs, IdentityEncoder(), IDENTITY_HEAD, seeds=[10 + i for i in range(n)],
                         resume=resume, **kwargs)


def _drive(vec: EncodedVecEnv, actions: np.ndarray) -> list[torch.Tensor]:
    return [vec.step(torch.from_numpy(a))[0]["policy"].clone() for a in actions]


PIPELINES = [{}, pytest.param({"pipeline": "overlapped"}, marks=pytest.mark.skipif(not fork_available(),
                                                                                     reason="needs fork")),
             pytest.param({"env_workers": 2}, marks=pytest.mark.skipif(not fork_available(), reason="needs fork"))]


@pytest.mark.parametrize("kwargs", PIPELINES, ids=["sequential", "overlapped", "env_workers"])
def test_a_resumed_adapter_continues_exactly_where_the_saved_one_stood(tmp_path, kwargs):
    actions = np.random.default_rng(0).uniform(-1, 1, (50, 4, 1)).astype(np.float32)
    whole = _vec(**kwargs)
    _drive(whole, actions[:23])  # several episodes of 12 steps have ended, one is in progress in every env
    save_state(tmp_path / "state.pt", {"env": whole.resume_state()})
    finished = list(whole.episodes)
    assert len(finished) >= 4
    later = _drive(whole, actions[23:])
    whole.close()

    resumed = _vec(resume=load_state(tmp_path / "state.pt")["env"], **kwargs)  # fresh envs, weights_only load
    assert resumed.total_steps == 23 * 4 and resumed.episodes == finished
    again = _drive(resumed, actions[23:])
    resumed.close()
    assert all(torch.equal(a, b) for a, b in zip(later, again, strict=True))
    assert resumed.episodes == whole.episodes and resumed.total_steps == whole.total_steps


def test_an_env_with_state_outside_its_generator_is_refused_rather_than_resumed_wrongly(tmp_path):
    # the plain lane toy draws how many resets it has seen into pixel (0, 0): a fresh env replays to
    # another frame, which the saved digest catches
    vec = _vec(env_class=LaneToyEnv)
    _drive(vec, np.zeros((15, 4, 1), np.float32))
    state = vec.resume_state()
    vec.close()
    with pytest.raises(ResumeMismatch, match="keeps state outside its np_random"):
        _vec(env_class=LaneToyEnv, resume=state)
    with pytest.raises(ResumeMismatch, match="does not fit"):
        _vec(n=3, resume=state)


class Crash(RuntimeError):
    pass


def _crash_after(episodes: int):
    seen = []

    def on_episode(record):
        seen.append(record)
        if len(seen) == episodes:
            raise Crash("killed")
    return on_episode


@pytest.mark.parametrize("e2e", [False, True], ids=["frozen", "e2e"])
def test_a_crashed_ppo_run_resumes_from_its_last_save_and_gives_the_uninterrupted_episodes(tmp_path, e2e):
    budget = Budget(env_steps=8 * 32 * 6)
    options = {"save_every_s": 0}  # after every iteration
    torch.manual_seed(0)  # the e2e encoder's initial weights: the same in all three runs
    encoder_state = TinyConvEncoder().state_dict()

    def job(folder, on_episode=None):
        made, _ = make_job(tmp_path / folder, budget=budget, options=options, e2e=e2e,
                           env_kwargs={"max_steps": 20}, state_file=tmp_path / folder / "state.pt")
        made.make_env = lambda i: ReplayableToyEnv(max_steps=20)
        if e2e:
            made.encoder.load_state_dict(encoder_state)
        if on_episode is not None:
            made.on_episode = on_episode
        return made

    whole = ppo.train(job("whole"))
    assert whole.resumed_from is None and (tmp_path / "whole" / "state.pt").is_file()

    with pytest.raises(Crash):
        ppo.train(job("crashed", _crash_after(len(whole.episodes) // 2)))
    saved = load_state(tmp_path / "crashed" / "state.pt")
    assert 0 < saved["iteration"] < whole.iterations
    resumed = ppo.train(job("crashed"))
    assert resumed.resumed_from == {"iteration": saved["iteration"], "env_steps": saved["env"]["total_steps"]}
    assert resumed.resumed_from["env_steps"] >= budget.env_steps // 3  # the rerun did only the rest
    assert resumed.episodes == whole.episodes
    assert (resumed.env_steps, resumed.iterations) == (whole.env_steps, whole.iterations)
    assert resumed.extra["kl_coef"] == whole.extra["kl_coef"]


def test_a_state_of_other_settings_or_a_damaged_one_is_not_resumed(tmp_path):
    state_file = tmp_path / "state.pt"
    job, _ = make_job(tmp_path, budget=Budget(env_steps=8 * 32 * 2), options={"save_every_s": 0},
                      state_file=state_file)
    job.make_env = lambda i: ReplayableToyEnv()
    job.on_episode = _crash_after(10)
    with pytest.raises(Crash):
        ppo.train(job)
    assert state_file.is_file()
    other, _ = make_job(tmp_path, seed=1, budget=Budget(env_steps=8 * 32 * 2), state_file=state_file)
    with pytest.warns(UserWarning, match="saved by a run with other settings"):
        result = ppo.train(other)
    assert result.resumed_from is None

    state_file.write_bytes(b"not a state")
    again, _ = make_job(tmp_path, budget=Budget(env_steps=8 * 32 * 2), state_file=state_file)
    with pytest.warns(UserWarning, match="not a readable resume state"):
        assert ppo.train(again).resumed_from is None


class Preempted(Exception):
    pass


def test_sigterm_saves_at_the_end_of_the_iteration_then_ends_as_the_signal_would(tmp_path):
    def preempted(signum, frame):
        raise Preempted

    previous = signal.signal(signal.SIGTERM, preempted)
    try:
        job, _ = make_job(tmp_path, budget=Budget(env_steps=8 * 32 * 6), state_file=tmp_path / "state.pt",
                          env_kwargs={"max_steps": 20})
        sent = []

        def on_episode(record):
            if record.episode == 12 and not sent:
                sent.append(os.kill(os.getpid(), signal.SIGTERM))
        job.on_episode = on_episode
        with pytest.raises(Preempted):  # the interval (300 s) never came: the signal made the save
            ppo.train(job)
        assert signal.getsignal(signal.SIGTERM) is preempted
        saved = load_state(tmp_path / "state.pt")
        assert saved["iteration"] >= 1 and len(saved["env"]["episodes"]) >= 13
    finally:
        signal.signal(signal.SIGTERM, previous)
