"""The rsl-rl VecEnv adapter: N gymnasium envs, a 4-frame stack each, one batched encoder call per step.

A frame travels like this::

    env.step(a_i) -> RGB frame uint8 (H, W, 3)          for each of the N envs, in-process
    -> stack (N, 3, 4, H, W) uint8, oldest frame first   (after a reset: the first frame 4 times)
    frozen encoder:    encoder(stack / 255) -> taps -> head.reduce(taps) -> {"policy": (N, *feature_shape)}
    trainable encoder: obs {"policy": stack}  (the encoder runs inside the actor/critic, see rl/networks.py)

So rsl-rl's rollout storage holds reduced features for a frozen encoder and uint8 clips for the ``e2e``
baseline, never float frames. For a state encoder (the ``state`` control, ``observation="state"``) the
frame is not used: each env's ``info["driving_state"]`` (from ``reset`` and every step, as float32
``(D,)``) goes through the encoder and ``head.reduce`` instead, one vector per env and no stack. The envs
are stepped in this process: on 2 cores a subprocess vector env
gains only ~1.2-1.6x (measured: docs/benchmarks.md), while one batched encoder call for all envs gains ~3-4x.

Episode accounting (rewards, lane invasions, collisions) happens here too, because only the adapter sees
each env's ``info``; every finished episode becomes an :class:`EpisodeRecord` passed to ``on_episode``.
"""

from __future__ import annotations

import os

os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")  # rsl_rl's logger imports GitPython; no git needed here

import contextlib
import dataclasses
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from offenc_bench.contracts import CLIP_FRAMES, EpisodeRecord, HeadSpec
from offenc_bench.rl.observations import observations_for
from offenc_bench.rl.resume import RESUME_VERSION, ResumeMismatch, restore_generator, stack_digest
from offenc_bench.rl.stepping import GroupStep, make_stepping

#: The observation group the adapter returns; rsl-rl maps the "actor" and "critic" sets onto it.
OBS_GROUP = "policy"

#: The per-step ``info`` keys of the env contract that episode accounting reads.
REQUIRED_INFO = ("lane_invasion", "collision", "route_id")


class EncodedVecEnv(VecEnv):
    """rsl-rl ``VecEnv`` over gymnasium driving envs with frame stacking and a batched encoder.

    Args:
        envs: the gymnasium envs (RGB uint8 ``(H, W, 3)`` observations, ``Box(-1, 1, (A,))`` actions).
        encoder: the video encoder; ``clips (B, 3, 4, H, W) float [0, 1] -> {"fmap", "proj"}``.
        head: the head whose ``reduce`` turns the encoder's taps into the policy's features.
        trainable_encoder: ``False``: the encoder is frozen (eval mode, run under ``torch.inference_mode``)
            and observations are reduced features. ``True`` (``e2e``): observations are the uint8 clips and
            the encoder belongs to the trainable networks.
        seeds: ``reset(seed=...)`` of each env's first reset (later resets continue the env's generator).
        device: where observations, rewards and the encoder live.
        on_episode: called with each finished episode's record, in order of finishing (env order within
            one step).
        max_episode_length: reported to rsl-rl; defaults to the first env's ``spec.max_episode_steps``
            (0 when unknown; rsl-rl only reads it to randomise initial episode lengths).
        reset_options: per env, the ``options`` of its every ``reset`` (an evaluation pins each env to a
            route and start this way); default none.
        pipeline: ``"sequential"`` (default): every env is stepped and encoded in this process, one batched
            encoder call per step. ``"overlapped"``: the last ``worker_envs`` envs are stepped, stacked and
            encoded in a forked worker process (:mod:`offenc_bench.rl.env_worker`) while this process does
            the same for the others; same episodes for a fixed seed. Needs a frozen encoder on the CPU, at
            least 4 envs (2 per group) and ``fork``; the main process's copies of the worker's envs are
            stale afterwards.
        worker_envs: how many envs the worker takes (overlapped only); default half, rounded up.
        threads: torch threads of each process while overlapped (set here, restored by :meth:`close`).
        observation: what the encoder reads: ``"frames"`` (4-frame clips) or ``"state"`` (each env's
            ``info["driving_state"]``; a frozen encoder only).
        env_workers: step the envs in that many forked subprocesses (:mod:`offenc_bench.rl.env_worker`),
            each a contiguous slice of the envs, while this process stacks the frames and encodes all envs
            in one batch (the pipeline is then sequential); the same episodes as in-process stepping. 0
            (default): in this process. An algorithm passes on ``TrainJob.options["env_workers"]``.
        resume: a :meth:`resume_state` of an earlier adapter over the same envs, seeds and options: the envs
            start where that one stood instead of from ``seeds`` (see :mod:`offenc_bench.rl.resume`), with
            its episode log and step count; :class:`~offenc_bench.rl.resume.ResumeMismatch` when an env
            does not replay to the saved frames.

    Tensors returned by :meth:`step` and :meth:`get_observations` are fresh each step and never modified
    afterwards (rsl-rl keeps a reference to the observation until after the next step). Called outside
    ``torch.inference_mode`` they are ordinary tensors, although the frozen encoder always runs inside it.
    """

    def __init__(
        self,
        envs: Sequence[gym.Env],
        encoder: torch.nn.Module,
        head: HeadSpec,
        *,
        trainable_encoder: bool = False,
        seeds: Sequence[int | None] | None = None,
        device: str | torch.device = "cpu",
        on_episode: Callable[[EpisodeRecord], None] | None = None,
        max_episode_length: int | None = None,
        reset_options: Sequence[dict[str, Any] | None] | None = None,
        pipeline: str = "sequential",
        worker_envs: int | None = None,
        threads: int = 1,
        observation: str = "frames",
        env_workers: int = 0,
        resume: Mapping[str, Any] | None = None,
    ) -> None:
        if observation == "state" and trainable_encoder:
            raise ValueError("a state encoder is never trained by the RL loss (trainable_encoder must be False)")
        self.observation = observation
        if len(envs) == 0:
            raise ValueError("EncodedVecEnv needs at least one env")
        seeds = list(seeds) if seeds is not None else [None] * len(envs)
        if len(seeds) != len(envs):
            raise ValueError(f"got {len(seeds)} seeds for {len(envs)} envs")
        self.reset_options = list(reset_options) if reset_options is not None else [None] * len(envs)
        if len(self.reset_options) != len(envs):
            raise ValueError(f"got {len(self.reset_options)} reset_options for {len(envs)} envs")
        space = envs[0].action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"the env's action space must be a 1-D Box (steering), got {space}")

        self.envs = list(envs)
        self.num_envs = len(self.envs)
        self.num_actions = int(space.shape[0])
        self.device = torch.device(device)
        self.head = head
        self.trainable_encoder = trainable_encoder
        self.encoder = encoder.to(self.device)
        if not trainable_encoder:
            self.encoder.eval()  # a frozen encoder is the harness's to put in eval mode, not the plugin's
        self.on_episode = on_episode or (lambda record: None)
        self.pipeline = pipeline
        self.obs = observations_for(observation, self.device)
        group = GroupStep(self.obs, self.reset_options, self._features)
        self._stepping = make_stepping(self.envs, group, self._policy, pipeline=pipeline, env_workers=env_workers,
                                       trainable_encoder=trainable_encoder, device=self.device,
                                       worker_envs=worker_envs, threads=threads)
        self.max_episode_length = int(max_episode_length or _spec_max_steps(self.envs[0]))

        #: Every finished episode so far, in order; ``episodes[k].episode == k``.
        self.episodes: list[EpisodeRecord] = []
        #: The env's ``info`` at the last step of each finished episode, and which env ran it.
        self.final_infos: list[dict[str, Any]] = []
        self.episode_envs: list[int] = []
        #: Each env's ``info`` from the latest step (before any auto-reset), for per-step event logs.
        self.last_infos: list[dict[str, Any]] = [{} for _ in self.envs]
        #: Env steps taken so far, summed over envs.
        self.total_steps = 0
        # Per-env running sums of the episode in progress.
        self._lengths = np.zeros(self.num_envs, dtype=np.int64)
        self._returns = np.zeros(self.num_envs, dtype=np.float64)
        self._lane_invasions = np.zeros(self.num_envs, dtype=np.int64)
        self._collisions = np.zeros(self.num_envs, dtype=np.int64)
        self.episode_length_buf = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)
        #: How each env's episode in progress began (``{"seed": s}`` or its generator's state before the
        #: reset) and the clipped actions it has taken since: what :meth:`resume_state` saves.
        self._starts: list[dict[str, Any] | None] = [{"seed": seed} for seed in seeds]
        self._actions: list[list[list[float]]] = [[] for _ in self.envs]
        self._clipped: np.ndarray | None = None

        try:
            if resume is None:
                first = self.obs.to_tensor([self.obs.seen(*env.reset(seed=seed, options=options)) for env, seed, options
                                            in zip(self.envs, seeds, self.reset_options, strict=True)])
                stack = self.obs.first_stack(first)
            else:
                stack, first = self._resume(resume)
            self._obs = self._observation(self._policy(stack))
            self.cfg: dict[str, Any] = {
                "num_envs": self.num_envs,
                "clip_frames": CLIP_FRAMES,
                "frame_shape": tuple(first.shape[1:]),
                "observation": observation,
                "obs_shape": self.obs_shape,
                "trainable_encoder": trainable_encoder,
                "pipeline": pipeline,
                "env_workers": self._stepping.env_workers,
            }
            self._stepping.start(stack)
        except BaseException:
            self._stepping.abort()
            raise

    @property
    def obs_shape(self) -> tuple[int, ...]:
        """Per-env shape of ``obs["policy"]``: features, or ``(3, 4, H, W)`` for a trainable encoder."""
        return tuple(self._obs[OBS_GROUP].shape[1:])

    def get_observations(self) -> TensorDict:
        """The current observations ``{"policy": (N, *obs_shape)}``."""
        return self._obs

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        """Step every env once; auto-reset the ones whose episode ended.

        Args:
            actions: ``(N, num_actions)`` raw policy outputs; clipped to the env's ``[-1, 1]`` here (the
                rollout keeps the unclipped sample so its log-probability stays exact).

        Returns:
            ``(obs, rewards (N,), dones (N,) long, extras)``. For an env whose episode ended, ``obs`` is the
            first clip of its next episode. ``extras["time_outs"]`` marks truncations (rsl-rl bootstraps them
            with the critic's value); ``extras["log"]`` has the values of the episodes that ended.
        """
        clipped = actions.detach().clamp(-1.0, 1.0).to("cpu", torch.float32).numpy()
        self._clipped = clipped  # each env's action joins its episode's replay log in _account
        policy, outcome = self._stepping.step(clipped)
        self._obs = self._observation(policy)
        return self._account(*outcome)

    def finished_since(self, count: int) -> list[tuple[EpisodeRecord, dict[str, Any], int]]:
        """``(record, the env's final info, env index)`` of every episode finished after the first
        ``count`` (``len(self.episodes)`` before a step gives the episodes that step finished)."""
        return list(zip(self.episodes[count:], self.final_infos[count:], self.episode_envs[count:], strict=True))

    def step_infos(self) -> list[dict[str, Any]]:
        """Each env's ``info`` of the latest step (before any auto-reset), in env order."""
        return list(self.last_infos)

    @contextlib.contextmanager
    def between_steps(self) -> Iterator[None]:
        """For work done while no env steps (PPO's update): the overlapped pipeline's worker is idle then,
        so this process gets back the torch threads it had before the pipeline took them down to
        ``threads``; elsewhere nothing changes."""
        with self._stepping.between_steps():
            yield

    def worker_processes(self) -> list[Any]:
        """The processes stepping envs besides this one (the overlapped worker, or the env workers)."""
        return self._stepping.processes()

    def resume_state(self) -> dict[str, Any]:
        """Everything a new adapter needs to continue exactly from here (``resume=``): the episode log, the
        step count, and per env how its episode in progress began, its actions since, its running sums and
        a digest of its current observation. Plain data (lists, dicts, numbers), so ``torch.load`` with
        ``weights_only=True`` reads it back. Call it between steps."""
        stacks = self._stepping.full_stack()
        return {
            "version": RESUME_VERSION,
            "observation": self.observation,
            "total_steps": self.total_steps,
            "episodes": [dataclasses.asdict(record) for record in self.episodes],
            "episode_envs": list(self.episode_envs),
            "envs": [
                {"start": self._starts[i], "actions": [list(a) for a in self._actions[i]],
                 "length": int(self._lengths[i]), "return": float(self._returns[i]),
                 "lane_invasions": int(self._lane_invasions[i]), "collisions": int(self._collisions[i]),
                 "stack_sha256": stack_digest(stacks[i])}
                for i in range(self.num_envs)
            ],
        }

    def close(self) -> None:
        """Close every env (and end the worker processes of the overlapped pipeline or ``env_workers``)."""
        self._stepping.close()

    def _account(
        self, rewards: np.ndarray, terminated: np.ndarray, truncated: np.ndarray, infos: list[dict[str, Any]],
        raw: list[float], starts: list[dict[str, Any] | None],
    ) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        """Episode accounting for one step of every env, in env order, and :meth:`step`'s return value
        around the observation already in ``self._obs``."""
        finished: list[EpisodeRecord] = []
        for i, info in enumerate(infos):
            self.last_infos[i] = info
            self._count(i, raw[i], info)
            self._actions[i].append([float(a) for a in self._clipped[i]])
            if terminated[i] or truncated[i]:
                finished.append(self._finish_episode(i, info))
                self._starts[i], self._actions[i] = starts[i], []
        self.total_steps += self.num_envs
        self.episode_length_buf = torch.from_numpy(self._lengths.copy()).to(self.device)
        done = torch.from_numpy(terminated | truncated).to(self.device)
        extras: dict[str, Any] = {
            "time_outs": torch.from_numpy(truncated & ~terminated).to(self.device),
            "log": _episode_log(finished, self.device),
        }
        return self._obs, torch.from_numpy(rewards).to(self.device), done.long(), extras

    # -- resuming ----------------------------------------------------------------------------------------

    def _resume(self, resume: Mapping[str, Any]) -> torch.Tensor:
        """Put every env where ``resume`` (a :meth:`resume_state`) left it by replaying its episode in
        progress, check each against the saved digest, restore the episode log: ``(stack, current frames)``."""
        saved_envs = resume.get("envs") or []
        if resume.get("version") != RESUME_VERSION or resume.get("observation") != self.observation \
                or len(saved_envs) != self.num_envs:
            raise ResumeMismatch(f"the saved state (version {resume.get('version')}, {len(saved_envs)} envs, "
                                 f"{resume.get('observation')}) does not fit this adapter (version "
                                 f"{RESUME_VERSION}, {self.num_envs} envs, {self.observation})")
        stacks, current = [], []
        for i, (env, saved) in enumerate(zip(self.envs, saved_envs, strict=True)):
            stack, frame, info = self._replay(i, env, saved)
            stacks.append(stack)
            current.append(frame)
            self.last_infos[i] = info
            self._starts[i], self._actions[i] = saved["start"], [list(a) for a in saved["actions"]]
        self.total_steps = int(resume["total_steps"])
        self.episodes = [EpisodeRecord(**record) for record in resume["episodes"]]
        self.episode_envs = [int(i) for i in resume["episode_envs"]]
        self.final_infos = [{} for _ in self.episodes]  # only an evaluation reads them, and it never resumes
        self.episode_length_buf = torch.from_numpy(self._lengths.copy()).to(self.device)
        return torch.stack(stacks), torch.stack(current)

    def _replay(self, i: int, env: gym.Env, saved: Mapping[str, Any]) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """Env ``i`` reset as its saved episode began and stepped with its saved actions: its observation
        (stack) then, its current frame and its last info; :class:`ResumeMismatch` where it replays to
        anything else than what was saved."""
        start, options = saved["start"] or {}, self.reset_options[i]
        if "seed" in start:
            reset = env.reset(seed=start["seed"], options=options)
        elif start.get("rng") is not None:
            restore_generator(env, start["rng"])
            reset = env.reset(options=options)
        else:
            raise ResumeMismatch(f"env {i} has no np_random generator, so its episode cannot be replayed")
        latest = self.obs.to_tensor([self.obs.seen(*reset)])  # a batch of this one env, as the stack rules take it
        stack, going = self.obs.first_stack(latest), np.zeros(1, dtype=bool)
        info: dict[str, Any] = {}
        for k, action in enumerate(saved["actions"]):
            frame, reward, terminated, truncated, info = env.step(np.asarray(action, dtype=np.float32))
            info = dict(info)
            self._count(i, float(reward), info)
            if terminated or truncated:
                raise ResumeMismatch(f"env {i} ended its episode at replayed step {k + 1} of "
                                     f"{len(saved['actions'])}: it does not replay as it ran")
            latest = self.obs.to_tensor([self.obs.seen(frame, info)])
            stack = self.obs.push(stack, latest, going, going)
        stack, latest = stack[0], latest[0]
        counted = (int(self._lengths[i]), float(self._returns[i]), int(self._lane_invasions[i]),
                   int(self._collisions[i]))
        expected = (saved["length"], saved["return"], saved["lane_invasions"], saved["collisions"])
        if counted != expected or stack_digest(stack) != saved["stack_sha256"]:
            raise ResumeMismatch(f"env {i} replays to another episode (steps, return, lane invasions, "
                                 f"collisions {counted}, saved {expected}, or another frame): it keeps state "
                                 "outside its np_random, so it cannot be resumed")
        return stack, latest, info

    # -- internals ---------------------------------------------------------------------------------------

    def _policy(self, stack: torch.Tensor) -> torch.Tensor:
        """The policy's observation of ``stack``: the features, or the stack itself for a trainable encoder."""
        return stack if self.trainable_encoder else self._features(stack, self.num_envs)

    def _observation(self, policy: torch.Tensor) -> TensorDict:
        """What rsl-rl reads: ``{"policy": policy}`` over the envs."""
        return TensorDict({OBS_GROUP: policy}, batch_size=[self.num_envs], device=self.device)

    def _count(self, i: int, reward: float, info: dict[str, Any]) -> None:
        self._lengths[i] += 1
        self._returns[i] += reward
        self._lane_invasions[i] += int(_info(info, "lane_invasion"))
        self._collisions[i] += int(_info(info, "collision"))

    def _finish_episode(self, i: int, info: dict[str, Any]) -> EpisodeRecord:
        record = EpisodeRecord(
            episode=len(self.episodes),
            route_id=str(_info(info, "route_id")),
            reward=float(self._returns[i]),
            steps=int(self._lengths[i]),
            lane_invasions=int(self._lane_invasions[i]),
            collisions=int(self._collisions[i]),
        )
        self._lengths[i] = 0
        self._returns[i] = 0.0
        self._lane_invasions[i] = 0
        self._collisions[i] = 0
        self.episodes.append(record)
        self.final_infos.append(dict(info))
        self.episode_envs.append(i)
        self.on_episode(record)
        return record


    def _features(self, stack: torch.Tensor, batch: int) -> torch.Tensor:
        """The frozen encoder and ``head.reduce`` on ``stack``: ``(batch, *feature_shape)`` float32."""
        with torch.inference_mode():
            taps = self.encoder(self.obs.encoder_input(stack))
            features = self.head.reduce(taps)
        if features.shape[0] != batch:
            raise ValueError(
                f"head {self.head.name!r}: reduce() returned shape {tuple(features.shape)}, "
                f"expected a leading batch of {batch}"
            )
        return features.float().clone()  # clone outside inference mode: an ordinary tensor


def _info(info: dict[str, Any], key: str) -> Any:
    try:
        return info[key]
    except KeyError:
        raise KeyError(
            f"env info has no {key!r}; the env contract requires {', '.join(REQUIRED_INFO)} in every info"
        ) from None


def _spec_max_steps(env: gym.Env) -> int:
    spec = getattr(env, "spec", None)
    return int(getattr(spec, "max_episode_steps", None) or 0)


def _episode_log(finished: Sequence[EpisodeRecord], device: torch.device) -> dict[str, torch.Tensor]:
    """rsl-rl ``extras["log"]``: the values of the episodes that ended this step (rsl-rl averages them)."""
    if not finished:
        return {}
    columns = {
        "/episode/reward": [r.reward for r in finished],
        "/episode/length": [float(r.steps) for r in finished],
        "/episode/lane_invasions": [float(r.lane_invasions) for r in finished],
        "/episode/collisions": [float(r.collisions) for r in finished],
    }
    return {key: torch.tensor(values, device=device) for key, values in columns.items()}
