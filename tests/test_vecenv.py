"""The rsl-rl VecEnv adapter: shapes, frame stacking, auto-reset, time-outs and episode records.

The toy env and the tiny encoders/head defined here are reused by ``test_ppo.py``.
"""

from __future__ import annotations

import math
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

from offenc_bench import EncoderSpec, EpisodeRecord, HeadSpec
from offenc_bench.rl.vecenv import EncodedVecEnv

# -- a tiny deterministic driving toy and tiny encoders ------------------------------------------------------


class LaneToyEnv(gym.Env):
    """1-D lane keeping: steering moves the car's lateral offset ``x``; noise pushes it around.

    The frame (RGB uint8, ``size`` x ``size``) is a grey road with a white column where the car is
    (column ~ (x + 1) / 2 of the width); pixel (0, 0) holds the step in the episode (red) and the number
    of resets so far (green), so tests can read frame order. Leaving ``|x| <= 0.5`` is a lane invasion
    (rising edge), ``|x| > 1`` a collision that ends the episode; reward is the paper's -2 / -30.
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(
        self,
        size: int = 16,
        max_steps: int = 40,
        noise: float = 0.1,
        start: float = 0.5,
        gain: float = 0.25,
        route_id: str = "toy",
    ) -> None:
        self.size, self.max_steps, self.noise, self.start, self.gain = size, max_steps, noise, start, gain
        self.route_id = route_id
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.resets = -1
        self.actions_seen: list[float] = []

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-self.start, self.start)) if self.start else 0.0
        self.t = 0
        self.in_lane = True
        self.resets += 1
        return self._frame(), self._info(False, False)

    def step(self, action):
        a = float(np.asarray(action).reshape(-1)[0])
        self.actions_seen.append(a)
        self.x += self.gain * a + self.noise * float(self.np_random.normal())
        self.t += 1
        out = abs(self.x) > 0.5
        invasion = out and self.in_lane
        self.in_lane = not out
        collision = abs(self.x) > 1.0
        reward = -2.0 * invasion - 30.0 * collision
        truncated = self.t >= self.max_steps and not collision
        return self._frame(), reward, collision, truncated, self._info(invasion, collision)

    def _frame(self) -> np.ndarray:
        img = np.full((self.size, self.size, 3), 80, dtype=np.uint8)
        col = int(np.clip(round((self.x + 1.0) / 2.0 * (self.size - 1)), 0, self.size - 1))
        img[1:, col] = 255
        img[0, 0] = (self.t % 256, self.resets % 256, 0)
        return img

    def _info(self, invasion: bool, collision: bool) -> dict:
        return {
            "lane_invasion": bool(invasion),
            "collision": bool(collision),
            "route_id": self.route_id,
            "route_completion": self.t / self.max_steps,
        }


class IdentityEncoder(nn.Module):
    """fmap = the clip itself, so tests can read the stacked frames back out of the features."""

    def forward(self, clips: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"fmap": clips, "proj": clips.flatten(1)}


class ColumnEncoder(nn.Module):
    """Parameter-free: average over image rows, keeping time and columns -> fmap (B, 3, 4, 1, W)."""

    def forward(self, clips: torch.Tensor) -> dict[str, torch.Tensor]:
        fmap = clips.mean(dim=3, keepdim=True)
        return {"fmap": fmap, "proj": fmap.flatten(1)}


class TinyConvEncoder(nn.Module):
    """A trainable Conv3d encoder (for the e2e path): (B, 3, 4, H, W) -> fmap (B, 8, 1, H/2, W/2)."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv3d(3, 8, kernel_size=(4, 3, 3), stride=(1, 2, 2), padding=(0, 1, 1))

    def forward(self, clips: torch.Tensor) -> dict[str, torch.Tensor]:
        fmap = torch.relu(self.conv(clips))
        return {"fmap": fmap, "proj": fmap.mean(dim=(2, 3, 4))}


def flat_reduce(taps) -> torch.Tensor:
    return taps["fmap"].flatten(1)


def build_mlp(shape: tuple[int, ...], out_dim: int) -> nn.Module:
    net = nn.Sequential(nn.Flatten(), nn.Linear(math.prod(shape), 64), nn.Tanh(), nn.Linear(64, out_dim))
    nn.init.zeros_(net[-1].bias)
    with torch.no_grad():
        net[-1].weight.mul_(0.1)  # initial policy mean ~0
    return net


FLAT_HEAD = HeadSpec(name="flat_mlp", reduce=flat_reduce, build=build_mlp)
IDENTITY_HEAD = HeadSpec(name="identity", reduce=lambda taps: taps["fmap"], build=build_mlp)
FROZEN_SPEC = EncoderSpec(name="columns", build=ColumnEncoder)
E2E_SPEC = EncoderSpec(name="tiny_e2e", build=TinyConvEncoder, trainable=True)


def make_vec(n: int = 3, encoder=None, head=IDENTITY_HEAD, trainable=False, **env_kwargs) -> EncodedVecEnv:
    envs = [LaneToyEnv(**env_kwargs) for _ in range(n)]
    return EncodedVecEnv(
        envs, encoder or IdentityEncoder(), head, trainable_encoder=trainable, seeds=list(range(n))
    )


def steps_in_frame(clip: torch.Tensor) -> list[int]:
    """The per-frame step counters of one float clip (3, 4, H, W) in [0, 1], oldest first."""
    return [round(v) for v in (clip[0, :, 0, 0] * 255).tolist()]


# -- tests ---------------------------------------------------------------------------------------------------


def test_shapes_and_vecenv_attributes():
    vec = make_vec(n=3, encoder=ColumnEncoder(), head=FLAT_HEAD)
    obs = vec.get_observations()
    assert vec.num_envs == 3 and vec.num_actions == 1
    assert obs.batch_size == torch.Size([3])
    assert obs["policy"].shape == (3, 3 * 4 * 1 * 16) and obs["policy"].dtype == torch.float32
    assert vec.obs_shape == (192,)
    obs, rew, dones, extras = vec.step(torch.zeros(3, 1))
    assert obs["policy"].shape == (3, 192)
    assert rew.shape == (3,) and rew.dtype == torch.float32
    assert dones.shape == (3,) and dones.dtype == torch.long
    assert extras["time_outs"].shape == (3,)
    assert isinstance(extras["log"], dict)
    assert vec.episode_length_buf.tolist() == [1, 1, 1]
    assert vec.total_steps == 3


def test_frame_stack_is_oldest_first_and_filled_with_first_frame_on_reset():
    vec = make_vec(n=2, noise=0.0, start=0.0)
    assert steps_in_frame(vec.get_observations()["policy"][0]) == [0, 0, 0, 0]
    expected = [[0, 0, 0, 1], [0, 0, 1, 2], [0, 1, 2, 3], [1, 2, 3, 4], [2, 3, 4, 5]]
    for want in expected:
        obs, *_ = vec.step(torch.zeros(2, 1))
        assert steps_in_frame(obs["policy"][0]) == want
        assert steps_in_frame(obs["policy"][1]) == want


def test_trainable_encoder_obs_are_uint8_clips():
    vec = make_vec(n=2, encoder=TinyConvEncoder(), head=FLAT_HEAD, trainable=True, noise=0.0, start=0.0)
    for _ in range(2):
        obs, *_ = vec.step(torch.zeros(2, 1))
    clips = obs["policy"]
    assert clips.dtype == torch.uint8 and clips.shape == (2, 3, 4, 16, 16)
    assert clips[0, 0, :, 0, 0].tolist() == [0, 0, 1, 2]
    assert vec.encoder.training  # the adapter leaves a trainable encoder's mode to the algorithm


def test_truncation_auto_resets_and_sets_time_outs():
    records: list[EpisodeRecord] = []
    envs = [LaneToyEnv(max_steps=3, noise=0.0, start=0.0, route_id=f"r{i}") for i in range(2)]
    vec = EncodedVecEnv(envs, IdentityEncoder(), IDENTITY_HEAD, seeds=[0, 1], on_episode=records.append)
    for _ in range(2):
        _, _, dones, extras = vec.step(torch.zeros(2, 1))
        assert dones.tolist() == [0, 0] and extras["time_outs"].tolist() == [False, False]
    obs, _, dones, extras = vec.step(torch.zeros(2, 1))
    assert dones.tolist() == [1, 1]
    assert extras["time_outs"].tolist() == [True, True]
    assert vec.episode_length_buf.tolist() == [0, 0]
    # The returned obs is the new episode's first frame, four times (step 0, reset count 1).
    assert steps_in_frame(obs["policy"][0]) == [0, 0, 0, 0]
    assert [round(v) for v in (obs["policy"][0, 1, :, 0, 0] * 255).tolist()] == [1, 1, 1, 1]
    assert [(r.episode, r.route_id, r.steps, r.reward) for r in records] == [
        (0, "r0", 3, 0.0),
        (1, "r1", 3, 0.0),
    ]
    assert extras["log"]["/episode/length"].tolist() == [3.0, 3.0]


def test_collision_terminates_without_time_out_and_records_the_episode():
    records: list[EpisodeRecord] = []
    envs = [LaneToyEnv(noise=0.0, start=0.0, gain=0.25)]
    vec = EncodedVecEnv(envs, IdentityEncoder(), IDENTITY_HEAD, seeds=[0], on_episode=records.append)
    # Actions are clipped to [-1, 1]: 5 x +1 moves x to 1.25 -> invasion at x=0.75, collision at x=1.25.
    for _ in range(5):
        _, rew, dones, extras = vec.step(torch.full((1, 1), 7.0))
    assert envs[0].actions_seen == [1.0] * 5
    assert dones.tolist() == [1] and extras["time_outs"].tolist() == [False]
    assert rew.tolist() == [-30.0]
    assert records == [EpisodeRecord(0, "toy", -32.0, 5, 1, 1)]
    assert vec.episodes == records
    assert extras["log"]["/episode/collisions"].tolist() == [1.0]


def test_episode_records_are_numbered_in_finishing_order_across_envs():
    records: list[EpisodeRecord] = []
    envs = [LaneToyEnv(max_steps=m, noise=0.0, start=0.0, route_id=str(m)) for m in (2, 3)]
    vec = EncodedVecEnv(envs, IdentityEncoder(), IDENTITY_HEAD, seeds=[0, 1], on_episode=records.append)
    for _ in range(6):
        vec.step(torch.zeros(2, 1))
    # env0 ends at steps 2, 4, 6; env1 at 3, 6 (env order breaks the tie at step 6).
    assert [(r.episode, r.route_id) for r in records] == [(0, "2"), (1, "3"), (2, "2"), (3, "2"), (4, "3")]


def test_frozen_encoder_runs_in_eval_and_inference_mode_and_obs_are_ordinary_tensors():
    class Probe(ColumnEncoder):
        def __init__(self):
            super().__init__()
            self.calls: list[tuple[bool, bool, int]] = []

        def forward(self, clips):
            self.calls.append((self.training, torch.is_inference_mode_enabled(), clips.shape[0]))
            assert clips.dtype == torch.float32 and 0.0 <= clips.min() and clips.max() <= 1.0
            return super().forward(clips)

    encoder = Probe()
    vec = make_vec(n=4, encoder=encoder, head=FLAT_HEAD)
    obs, *_ = vec.step(torch.zeros(4, 1))
    assert encoder.calls == [(False, True, 4), (False, True, 4)]  # one batched call per reset/step
    assert not obs["policy"].is_inference() and not obs["policy"].requires_grad


def test_returned_observations_are_never_modified_by_later_steps():
    for trainable in (False, True):
        vec = make_vec(n=2, trainable=trainable, max_steps=2, noise=0.0, start=0.0)
        first = vec.get_observations()
        kept = first["policy"].clone()
        for _ in range(3):  # includes an auto-reset
            vec.step(torch.zeros(2, 1))
        assert torch.equal(first["policy"], kept)


def test_seeds_fix_each_envs_start_and_step_works_under_inference_mode():
    a = make_vec(n=3, encoder=ColumnEncoder(), head=FLAT_HEAD)
    b = make_vec(n=3, encoder=ColumnEncoder(), head=FLAT_HEAD)
    assert torch.equal(a.get_observations()["policy"], b.get_observations()["policy"])
    assert len({round(env.x, 6) for env in a.envs}) == 3  # different seeds per env
    with torch.inference_mode():  # how the PPO rollout calls it, auto-resets included
        for _ in range(45):
            a.step(torch.ones(3, 1))
    a.step(torch.ones(3, 1))  # and outside inference mode after that
    assert len(a.episodes) >= 3


def test_rejects_envs_that_break_the_contract():
    class NoInfo(LaneToyEnv):
        def _info(self, invasion, collision):
            return {"route_id": "x"}

    class Gray(LaneToyEnv):
        def _frame(self):
            return np.zeros((16, 16), dtype=np.uint8)

    vec = EncodedVecEnv([NoInfo()], IdentityEncoder(), IDENTITY_HEAD)
    with pytest.raises(KeyError, match="lane_invasion"):
        vec.step(torch.zeros(1, 1))
    with pytest.raises(ValueError, match="RGB uint8"):
        EncodedVecEnv([Gray()], IdentityEncoder(), IDENTITY_HEAD)


def test_real_random_encoder_and_heads_from_the_registry():
    from offenc_bench.plugins import build_registry

    registry = build_registry()
    encoder = registry.get("encoder", "random").build(width=4)
    for head_name, ndim in (("avg1d_s", 1), ("avg2d_s", 3), ("pro1d_s", 1)):
        head = registry.get("head", head_name)
        vec = EncodedVecEnv([LaneToyEnv(size=64) for _ in range(2)], encoder, head, seeds=[0, 1])
        obs, *_ = vec.step(torch.zeros(2, 1))
        assert obs["policy"].dim() == 1 + ndim and obs["policy"].shape[0] == 2


def test_finished_since_pairs_each_new_episode_with_its_final_info_and_env():
    envs = [LaneToyEnv(max_steps=5, noise=0.0) for _ in range(3)]
    vec = EncodedVecEnv(envs, TinyConvEncoder(), FLAT_HEAD, seeds=[0, 1, 2])
    try:
        assert vec.finished_since(0) == []
        seen = 0
        for _ in range(5):
            seen = len(vec.episodes)
            vec.step(torch.zeros(3, 1))
        finished = vec.finished_since(seen)
        assert [i for _, _, i in finished] == [0, 1, 2]  # all three truncate at step 5
        assert all(record.steps == 5 and info == vec.step_infos()[i] for record, info, i in finished)
        assert vec.finished_since(len(vec.episodes)) == []
    finally:
        vec.close()
