"""How the vector env (:mod:`offenc_bench.rl.vecenv`) steps its envs: one small class per strategy behind one
interface, each giving the same episodes for the same seeds.

- :class:`InProcess` (``pipeline="sequential"``): every env stepped here, one batched encoder call per step.
- :class:`Overlapped` (``pipeline="overlapped"``): the last envs stepped, stacked and encoded in a forked
  worker (:class:`~offenc_bench.rl.env_worker.EnvWorker`) while this process does the same for the others.
- :class:`EnvWorkers` (``env_workers=N``): the envs stepped in N forked subprocesses, each a contiguous
  slice, while this process stacks the frames and encodes every env in one batch.

A strategy is made before the first reset (:meth:`Stepping.start` hands it the envs' first observations,
so a worker forks with its envs already reset) and answers :meth:`Stepping.step` with the policy's
observation and the step's outcome; episode accounting stays with the vector env, in env order.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from offenc_bench.rl.env_worker import EnvWorker, fork_available
from offenc_bench.rl.observations import Observations
from offenc_bench.rl.resume import generator_state

#: ``pipeline`` values: everything in this process, or two groups of envs side by side.
PIPELINES = ("sequential", "overlapped")

#: ``(rewards, terminated, truncated, infos, raw rewards, starts)`` of one step, in env order.
Outcome = tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]], list[float], list[dict[str, Any] | None]]


class GroupStep:
    """One group of envs' step, in this process or in a worker: step, auto-reset, stack, encode.

    Args:
        observations: what the encoder reads (:mod:`offenc_bench.rl.observations`).
        reset_options: per env of the whole vector env, the ``options`` of its every reset.
        features: ``features(stack, batch)``, the frozen encoder and the head's ``reduce`` on a stack.
    """

    def __init__(self, observations: Observations, reset_options: Sequence[dict[str, Any] | None],
                 features: Callable[[torch.Tensor, int], torch.Tensor]) -> None:
        self.observations = observations
        self.reset_options = list(reset_options)
        self.features = features

    def env_frames(self, first: int, envs: Sequence[gym.Env], actions: np.ndarray) -> tuple[list[np.ndarray], ...]:
        """Step the envs and auto-reset finished ones: ``(frames, rewards, terminated, truncated, infos, raw
        rewards, starts)``, ``frames`` what each env shows now (a new episode's first frame where one
        ended), ``starts`` the generator state each reset began from (None where no episode ended).
        ``first`` is the group's first env's index in the vector env."""
        n = len(envs)
        rewards = np.zeros(n, dtype=np.float32)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        infos, raw, frames, starts = [], [], [], []
        seen = self.observations.seen
        for j, env in enumerate(envs):
            frame, reward, term, trunc, info = env.step(actions[j])
            rewards[j], terminated[j], truncated[j] = reward, term, trunc
            infos.append(dict(info))  # a copy taken before reset, in case the env reuses its info dict
            raw.append(float(reward))  # episode returns sum the env's own floats
            shown, start = seen(frame, info), None
            if term or trunc:
                start = {"rng": generator_state(env)}  # what the next episode is drawn from, for a resume
                shown = seen(*env.reset(options=self.reset_options[first + j]))
            frames.append(shown)
            starts.append(start)
        return frames, rewards, terminated, truncated, infos, raw, starts

    def step_envs(self, first: int, envs: Sequence[gym.Env], stack: torch.Tensor, actions: np.ndarray) -> tuple:
        """:meth:`env_frames`, then the new frames pushed into ``stack``: ``(stack, *outcome)``."""
        frames, *outcome = self.env_frames(first, envs, actions)
        terminated, truncated = outcome[1], outcome[2]
        new = self.observations.to_tensor(frames)
        return (self.observations.push(stack, new, terminated, truncated), *outcome)

    def step_encoded(self, first: int, envs: Sequence[gym.Env], stack: torch.Tensor, actions: np.ndarray) -> tuple:
        """What an overlapped worker does for its group: :meth:`step_envs`, then the encoder on the new
        stack: ``(stack, features, *outcome)``."""
        stack, *outcome = self.step_envs(first, envs, stack, actions)
        return (stack, self.features(stack, len(envs)), *outcome)

    def step_frames(self, first: int, envs: Sequence[gym.Env], stack: torch.Tensor, actions: np.ndarray) -> tuple:
        """What an env worker does (``env_workers``), in :class:`EnvWorker`'s reply layout: the new frames
        stand where an overlapped group's features would, and no stack is kept there."""
        frames, *outcome = self.env_frames(first, envs, actions)
        return (stack, torch.from_numpy(np.stack(frames)), *outcome)


class Stepping:
    """The interface every strategy keeps (the sequential behaviour, which the others refine)."""

    #: env worker processes (for ``cfg["env_workers"]``).
    env_workers = 0

    def __init__(self, envs: Sequence[gym.Env], group: GroupStep, observe: Callable[[torch.Tensor], torch.Tensor]):
        self.envs = list(envs)
        self.group = group
        self.observe = observe  # stack -> the policy's observation (features, or the stack itself for e2e)
        self.stack: torch.Tensor | None = None

    def start(self, stack: torch.Tensor) -> None:
        """Take over the envs' first observations (after their reset or a resume's replay)."""
        self.stack = stack

    def step(self, clipped: np.ndarray) -> tuple[torch.Tensor, Outcome]:
        """Step every env once with ``clipped`` actions: the policy's observation and the outcome."""
        self.stack, *outcome = self.group.step_envs(0, self.envs, self.stack, clipped)
        return self.observe(self.stack), tuple(outcome)

    def full_stack(self) -> torch.Tensor:
        """Every env's current observation before encoding, in env order."""
        return self.stack

    @contextlib.contextmanager
    def between_steps(self) -> Iterator[None]:
        """For work done while no env steps (PPO's update)."""
        yield

    def processes(self) -> list[Any]:
        """The worker processes this strategy runs (none in this process)."""
        return []

    def abort(self) -> None:
        """Undo what was set up when construction of the vector env fails part-way."""

    def close(self) -> None:
        """Close every env (and end the workers)."""
        for env in self.envs:
            env.close()


class InProcess(Stepping):
    """``pipeline="sequential"``: every env stepped and encoded in this process."""


class Overlapped(Stepping):
    """``pipeline="overlapped"``: the last ``worker_envs`` envs in a forked worker, stepped and encoded there
    while this process does its own group; needs a frozen encoder on the CPU, at least 4 envs and ``fork``.
    Each process runs torch on ``threads`` threads while stepping; this process gets its own back between
    steps and on :meth:`close`."""

    def __init__(self, envs: Sequence[gym.Env], group: GroupStep, observe: Callable[[torch.Tensor], torch.Tensor],
                 *, trainable_encoder: bool, device: torch.device, worker_envs: int | None, threads: int) -> None:
        super().__init__(envs, group, observe)
        reasons = overlap_obstacles(len(self.envs), trainable_encoder, device)
        if reasons:
            raise ValueError(f"pipeline 'overlapped' is not possible here: {'; '.join(reasons)}")
        n = len(self.envs) - len(self.envs) // 2 if worker_envs is None else worker_envs
        if not isinstance(n, int) or isinstance(n, bool) or not 2 <= n <= len(self.envs) - 2:
            raise ValueError(f"worker_envs must be an integer in [2, {len(self.envs) - 2}] (each group "
                             f"needs at least 2 envs), got {worker_envs!r}")
        if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
            raise ValueError(f"threads must be a positive integer, got {threads!r}")
        self.split = len(self.envs) - n  # this process's group: envs[:split]
        self.threads = threads
        self.device = device
        self.worker: EnvWorker | None = None
        self.threads_before = torch.get_num_threads()

    def limit_threads(self) -> None:
        """Run torch on ``threads`` threads from now on: before the first reset and encoding, so both
        groups compute on the same thread count."""
        torch.set_num_threads(self.threads)

    def start(self, stack: torch.Tensor) -> None:
        k = self.split
        self.worker = EnvWorker(self.envs[k:], stack[k:], partial(self.group.step_encoded, k), self.threads)
        self.stack = stack[:k]  # this process's group; the worker holds the rest

    def step(self, clipped: np.ndarray) -> tuple[torch.Tensor, Outcome]:
        k = self.split
        self.worker.send_step(clipped[k:])  # the worker's group steps while this process does its own
        self.stack, mine, r_a, te_a, tr_a, infos_a, raw_a, starts_a = self.group.step_encoded(
            0, self.envs[:k], self.stack, clipped[:k])
        theirs, r_b, te_b, tr_b, infos_b, raw_b, starts_b = self.worker.receive()
        policy = torch.cat((mine, torch.from_numpy(theirs).to(self.device)))
        return policy, (np.concatenate((r_a, r_b)), np.concatenate((te_a, te_b)), np.concatenate((tr_a, tr_b)),
                        infos_a + infos_b, raw_a + raw_b, starts_a + starts_b)

    def full_stack(self) -> torch.Tensor:
        return torch.cat((self.stack.cpu(), torch.from_numpy(self.worker.stack())))

    @contextlib.contextmanager
    def between_steps(self) -> Iterator[None]:
        """The worker is idle while no env steps, so this process gets back the torch threads it had
        before the pipeline took them down to ``threads``."""
        during = torch.get_num_threads()
        torch.set_num_threads(self.threads_before)
        try:
            yield
        finally:
            torch.set_num_threads(during)

    def processes(self) -> list[Any]:
        return [] if self.worker is None else [self.worker.process]

    def abort(self) -> None:
        torch.set_num_threads(self.threads_before)  # close() will never run: give torch its threads back now

    def close(self) -> None:
        worker, self.worker = self.worker, None
        try:
            if worker is not None:
                worker.close()  # closes the worker's envs there
        finally:
            for env in self.envs[: self.split]:
                env.close()
            torch.set_num_threads(self.threads_before)


class EnvWorkers(Stepping):
    """``env_workers=N``: the envs stepped in N forked subprocesses, each a contiguous slice; the frames are
    stacked and encoded here in one batch, exactly as :class:`InProcess` does, so the episodes are the same."""

    def __init__(self, envs: Sequence[gym.Env], group: GroupStep, observe: Callable[[torch.Tensor], torch.Tensor],
                 *, workers: int) -> None:
        super().__init__(envs, group, observe)
        self.slices = _slices(len(self.envs), workers)
        self.env_workers = len(self.slices)
        self.workers: list[EnvWorker] = []

    def start(self, stack: torch.Tensor) -> None:
        self.stack = stack
        for first, last in self.slices:  # forked after the reset: each inherits its envs as they are
            self.workers.append(EnvWorker(self.envs[first:last], torch.empty(0),
                                          partial(self.group.step_frames, first), 1))

    def step(self, clipped: np.ndarray) -> tuple[torch.Tensor, Outcome]:
        for (first, last), worker in zip(self.slices, self.workers, strict=True):
            worker.send_step(clipped[first:last])
        parts = [worker.receive() for worker in self.workers]
        new = self.group.observations.to_tensor(np.concatenate([p[0] for p in parts]))
        rewards, terminated, truncated = (np.concatenate([p[k] for p in parts]) for k in (1, 2, 3))
        infos = [info for p in parts for info in p[4]]
        raw = [r for p in parts for r in p[5]]
        starts = [start for p in parts for start in p[6]]
        self.stack = self.group.observations.push(self.stack, new, terminated, truncated)
        return self.observe(self.stack), (rewards, terminated, truncated, infos, raw, starts)

    def processes(self) -> list[Any]:
        return [worker.process for worker in self.workers]

    def abort(self) -> None:
        for worker in self.workers:
            worker.close()

    def close(self) -> None:
        workers, self.workers = self.workers, []
        for worker in workers:
            worker.close()  # closes its envs there


def make_stepping(envs: Sequence[gym.Env], group: GroupStep, observe: Callable[[torch.Tensor], torch.Tensor], *,
                  pipeline: str, env_workers: int, trainable_encoder: bool, device: torch.device,
                  worker_envs: int | None, threads: int) -> Stepping:
    """The strategy ``pipeline`` and ``env_workers`` ask for, their values checked with clear errors."""
    if pipeline not in PIPELINES:
        raise ValueError(f"pipeline must be one of {', '.join(PIPELINES)}, got {pipeline!r}")
    overlapped = None
    if pipeline == "overlapped":
        overlapped = Overlapped(envs, group, observe, trainable_encoder=trainable_encoder, device=device,
                                worker_envs=worker_envs, threads=threads)
    workers = check_env_workers(env_workers, len(envs), pipeline)
    if overlapped is not None:
        overlapped.limit_threads()
        return overlapped
    if workers:
        return EnvWorkers(envs, group, observe, workers=workers)
    return InProcess(envs, group, observe)


def check_env_workers(env_workers: int, num_envs: int, pipeline: str) -> int:
    """``env_workers`` checked: 0 (step in this process) or 1..num_envs subprocesses, sequential only."""
    if not isinstance(env_workers, int) or isinstance(env_workers, bool) or not 0 <= env_workers <= num_envs:
        raise ValueError(f"env_workers must be an integer in [0, {num_envs}] (0: step the envs in this "
                         f"process), got {env_workers!r}")
    if env_workers and pipeline != "sequential":
        raise ValueError(f"env_workers steps the envs in subprocesses, which pipeline {pipeline!r} cannot "
                         "combine with; use pipeline 'sequential' with env_workers")
    if env_workers and not fork_available():
        raise ValueError("env_workers needs the 'fork' start method, which this platform lacks")
    return env_workers


def _slices(num_envs: int, workers: int) -> list[tuple[int, int]]:
    """Contiguous ``(first, last)`` env ranges of ``workers`` near-equal groups (none when 0)."""
    bounds = [round(k * num_envs / workers) for k in range(workers + 1)] if workers else []
    return list(zip(bounds[:-1], bounds[1:], strict=True))


def overlap_obstacles(num_envs: int, trainable_encoder: bool, device: str | torch.device) -> list[str]:
    """Why ``pipeline="overlapped"`` cannot run with these settings (empty: it can)."""
    reasons = []
    if trainable_encoder:
        reasons.append("the encoder is trainable (e2e runs it inside the actor-critic)")
    if torch.device(device).type != "cpu":
        reasons.append(f"the device is {torch.device(device)} (the worker runs on the CPU)")
    if num_envs < 4:
        reasons.append(f"{num_envs} envs (each group needs at least 2)")
    if not fork_available():
        reasons.append("this platform cannot fork")
    return reasons
