"""The ``ppo`` plugin: paper defaults, the KL-penalty rule, value clipping, learning, seeding, e2e.

The paper's RLlib terms (value clip of the squared error, L1/L2 on the heads, an actor with mean and log-std
outputs, critic output gain 1) are the defaults; each test checks them against a hand computation and the
plugin's earlier behaviour one option away.
"""

from __future__ import annotations

import math
from functools import partial
from pathlib import Path

import pytest
import torch
from offenc_bench_plugins.algorithms import ppo
from offenc_bench_plugins.heads.common import build_fc_head
from test_vecenv import (
    E2E_SPEC,
    FLAT_HEAD,
    FROZEN_SPEC,
    ColumnEncoder,
    LaneToyEnv,
    TinyConvEncoder,
    flat_reduce,
)
from torch import nn

from offenc_bench import Budget, EpisodeRecord, HeadSpec, TrainJob
from offenc_bench.plugins import build_registry
from offenc_bench.rl.vecenv import EncodedVecEnv

#: Small, fast settings for the toy env; the learning rate is raised from the paper's 2e-5 on purpose.
FAST = {"num_steps_per_env": 32, "minibatch_size": 64, "learning_rate": 1e-3, "tensorboard": False}


def make_job(
    tmp_path: Path, *, seed=0, num_envs=8, budget=None, options=None, e2e=False, env_kwargs=None, **kw
):
    records: list[EpisodeRecord] = []
    job = TrainJob(
        make_env=lambda i: LaneToyEnv(**(env_kwargs or {})),
        num_envs=num_envs,
        encoder=TinyConvEncoder() if e2e else ColumnEncoder(),
        encoder_spec=E2E_SPEC if e2e else FROZEN_SPEC,
        head=FLAT_HEAD,
        seed=seed,
        budget=budget or Budget(env_steps=num_envs * 32),
        options={**FAST, **(options or {})},
        log_dir=tmp_path / "logs",
        on_episode=records.append,
        **kw,
    )
    return job, records


def rollout_and_update(alg: ppo.KLPenaltyPPO, env: EncodedVecEnv, steps: int) -> dict[str, float]:
    rollout(alg, env, steps)
    return alg.update()


def build(
    tmp_path: Path, seed: int = 0, head: HeadSpec = FLAT_HEAD, **options
) -> tuple[ppo.KLPenaltyPPO, EncodedVecEnv]:
    torch.manual_seed(seed)
    opts = ppo.resolve_options({**FAST, **options})
    env = EncodedVecEnv([LaneToyEnv() for _ in range(4)], ColumnEncoder(), head, seeds=[0, 1, 2, 3])
    alg = ppo.build_algorithm(ppo.rsl_rl_config(opts, 4), env, head, None, True, "cpu")
    alg.train_mode()
    return alg, env


#: One epoch of one minibatch: the update's statistics are the loss terms at the rollout's parameters.
ONE_MINIBATCH = {"num_learning_epochs": 1, "minibatch_size": 128}  # 4 envs x 32 steps = 128

#: This plugin's PPO before it followed RLlib: each of the four departures, one option away.
LEGACY = {
    "value_clip_mode": "ppo2",
    "l1_coef": 0.0,
    "l2_coef": 0.0,
    "free_log_std": True,
    "critic_output_gain": None,
}

#: The built-in FC head (``xl``: 400, 100) on the toy's flat features, for init-scale checks.
FC_XL_HEAD = HeadSpec(name="fc_xl", reduce=flat_reduce, build=partial(build_fc_head, size="xl"))


def rollout(alg: ppo.KLPenaltyPPO, env: EncodedVecEnv, steps: int) -> None:
    obs = env.get_observations()
    with torch.inference_mode():
        for _ in range(steps):
            obs, rewards, dones, extras = env.step(alg.act(obs))
            alg.process_env_step(obs, rewards, dones, extras)
        alg.compute_returns(obs)


def linear_weights(net: nn.Module) -> list[torch.Tensor]:
    return [m.weight for m in net.modules() if isinstance(m, nn.Linear)]


# -- registration, defaults, options -------------------------------------------------------------------------


def test_registered_through_its_entry_point_with_the_paper_defaults():
    spec = build_registry().get("algorithm", "ppo")
    assert spec.train is ppo.train and spec.defaults is ppo.DEFAULTS
    d = ppo.DEFAULTS
    assert (d["num_steps_per_env"], d["minibatch_size"], d["num_learning_epochs"]) == (64, 128, 3)
    assert (d["clip_param"], d["value_clip"], d["kl_coef"], d["kl_target"]) == (0.1, 10.0, 0.3, 0.03)
    assert (d["lam"], d["gamma"], d["entropy_coef"], d["learning_rate"]) == (0.95, 0.9, 0.0, 2e-5)
    cfg = ppo.rsl_rl_config(ppo.resolve_options({}), num_envs=10)
    assert cfg["algorithm"]["num_mini_batches"] == 5  # 10 x 64 = 640 = 5 x 128
    assert cfg["algorithm"]["class_name"] == "offenc_bench_plugins.algorithms.ppo:KLPenaltyPPO"
    assert cfg["actor"]["class_name"] == cfg["critic"]["class_name"] == "offenc_bench.rl.networks:HeadModel"


def test_options_are_validated_with_precise_errors():
    with pytest.raises(ValueError, match="unknown ppo option 'lr'"):
        ppo.resolve_options({"lr": 1e-3})
    with pytest.raises(ValueError, match="'gamma' must be a number in"):
        ppo.resolve_options({"gamma": 1.5})
    with pytest.raises(ValueError, match="'num_steps_per_env' must be a positive integer"):
        ppo.resolve_options({"num_steps_per_env": 0})
    assert ppo.resolve_options({"value_clip": None})["value_clip"] is None


def test_the_paper_rllib_choices_are_the_defaults_and_validated():
    d = ppo.DEFAULTS
    assert (d["value_clip_mode"], d["free_log_std"], d["critic_output_gain"]) == ("rllib", False, 1.0)
    assert (d["l1_coef"], d["l2_coef"]) == (1e-5, 1e-4)
    assert ppo.resolve_options(LEGACY) == {**d, **LEGACY, "pipeline": None, "env_workers": None,
                                                 "save_every_s": None}  # runtime: unset
    with pytest.raises(ValueError, match="ppo option 'value_clip_mode' must be one of 'rllib', 'ppo2', got 'clip'"):
        ppo.resolve_options({"value_clip_mode": "clip"})
    for name in ("l1_coef", "l2_coef"):
        with pytest.raises(ValueError, match=f"'{name}' must be a number >= 0"):
            ppo.resolve_options({name: -1e-4})
    with pytest.raises(ValueError, match="'free_log_std' must be true or false"):
        ppo.resolve_options({"free_log_std": "yes"})
    with pytest.raises(ValueError, match="'critic_output_gain' must be a positive number or null"):
        ppo.resolve_options({"critic_output_gain": 0})


def test_budget_without_bounds_is_refused(tmp_path):
    job, _ = make_job(tmp_path, budget=Budget())
    with pytest.raises(ValueError, match="neither episodes nor env_steps"):
        ppo.train(job)


# -- the KL penalty and the value clip -----------------------------------------------------------------------


def test_kl_coef_adaptation_rule():
    assert ppo.adapt_kl_coef(0.3, mean_kl=0.07, kl_target=0.03) == pytest.approx(0.45)  # > 2 x target
    assert ppo.adapt_kl_coef(0.3, mean_kl=0.01, kl_target=0.03) == pytest.approx(0.15)  # < target / 2
    for kl in (0.015, 0.03, 0.06):  # inside [target / 2, 2 x target]: unchanged
        assert ppo.adapt_kl_coef(0.3, mean_kl=kl, kl_target=0.03) == 0.3


def test_rllib_value_clip_clamps_the_squared_error():
    returns = torch.zeros(4, 1)
    values = torch.tensor([[1.0], [-2.0], [5.0], [-4.0]], requires_grad=True)
    loss = ppo.rllib_value_loss(values, returns, value_clip=10.0)
    # Squared errors 1, 4, 25, 16 -> clamped at 10: 1, 4, 10, 10.
    assert loss.item() == pytest.approx((1 + 4 + 10 + 10) / 4)
    loss.backward()
    # d/dV of (V - R)^2 / 4 where not clamped; no gradient where the squared error is past the clip.
    assert values.grad.flatten().tolist() == pytest.approx([2 * 1 / 4, 2 * -2 / 4, 0.0, 0.0])
    assert ppo.rllib_value_loss(values, returns, None).item() == pytest.approx((1 + 4 + 25 + 16) / 4)
    # The mode picks the rule; ppo2's clip of V - V_old (0 here, 10 allowed) leaves the plain MSE.
    old = torch.zeros(4, 1)
    assert ppo.value_loss(values, old, returns, 10.0, "rllib").item() == pytest.approx(25 / 4)
    assert ppo.value_loss(values, old, returns, 10.0, "ppo2").item() == pytest.approx(46 / 4)


@pytest.mark.parametrize("mode", ["rllib", "ppo2"])
def test_update_uses_the_value_clip_mode(tmp_path, mode):
    """At the rollout's parameters V = V_old: ppo2's loss is the plain MSE, RLlib's clamps each term at 10."""
    alg, env = build(tmp_path, value_clip_mode=mode, **ONE_MINIBATCH)
    rollout(alg, env, steps=32)
    squared = (alg.storage.values - alg.storage.returns).pow(2).flatten()
    assert (squared > 10).any() and (squared < 10).any()  # collisions (-30) put some targets far away
    expected = squared.clamp(max=10.0).mean() if mode == "rllib" else squared.mean()
    assert alg.update()["value"] == pytest.approx(expected.item(), rel=1e-5)


def test_update_clips_the_value_change_at_value_clip_not_at_clip_param(tmp_path):
    """ppo2 mode with the stored (old) values moved 1.0 away from the critic's: a clip of 10 leaves the
    change alone, so the loss is max((V - R)^2, (V - R)^2); clip_param's 0.1 would clip it to 0.1."""
    alg, env = build(tmp_path, value_clip_mode="ppo2", value_clip=10.0, clip_param=0.1, **ONE_MINIBATCH)
    rollout(alg, env, steps=32)
    values = alg.storage.values.clone()  # the critic's values at the rollout's parameters
    alg.storage.values += 1.0  # pretend the rollout's critic said 1 more: V - V_old = -1
    returns = alg.storage.returns
    expected = (values - returns).pow(2).mean().item()
    clipped_at_param = torch.maximum((values - returns).pow(2), (values + 0.9 - returns).pow(2)).mean().item()
    assert abs(expected - clipped_at_param) > 1e-3  # the two rules tell apart on this batch
    assert alg.update()["value"] == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize(("statistic", "kl", "kl_coef"), [
    ("all_steps", (4 * 0.5 + 2 * 0.001) / 6, 0.45),  # Ray 2.9: every SGD step -> 0.334 > 2 x target
    ("last_epoch", 0.001, 0.15),  # the last epoch's two minibatches -> under half the target
    ("last_minibatch", 0.001, 0.15),  # Ray 2.40's new stack: the last minibatch alone
])
def test_kl_coef_adapts_to_the_kl_statistic_of_the_chosen_release(tmp_path, monkeypatch, statistic, kl, kl_coef):
    """KL 0.5 in the first two epochs' minibatches, 0.001 in the last epoch's: the mean over every SGD
    step (RLlib 2.9) raises the coefficient, the last epoch's or minibatch's halves it."""
    alg, env = build(tmp_path, num_learning_epochs=3, minibatch_size=64, kl_statistic=statistic)  # 2 per epoch
    rollout(alg, env, steps=32)
    script = iter([0.5, 0.5, 0.5, 0.5, 0.001, 0.001])
    keys = ("surrogate", "value", "entropy", "weight_penalty", "clip_fraction")
    monkeypatch.setattr(alg, "_update_minibatch", lambda batch: {**dict.fromkeys(keys, 0.0), "kl": next(script)})
    stats = alg.update()
    assert stats["kl"] == pytest.approx(kl) and stats["kl_coef"] == pytest.approx(0.3)
    assert alg.kl_coef == pytest.approx(kl_coef)


def test_kl_statistic_is_checked():
    with pytest.raises(ValueError, match="kl_statistic"):
        ppo.iteration_kl([[0.1]], "median")


def test_l1_l2_penalty_on_the_head_weights_by_hand(tmp_path):
    l1, l2 = 1e-3, 1e-2
    alg, env = build(tmp_path, l1_coef=l1, l2_coef=l2, **ONE_MINIBATCH)
    weights = linear_weights(alg.actor.net) + linear_weights(alg.critic.net)  # 2 + 2 matrices, no biases
    assert {id(w) for w in alg.head_weights} == {id(w) for w in weights}
    expected = sum(l1 * w.abs().sum().item() + l2 * w.pow(2).sum().item() for w in weights)
    rollout(alg, env, steps=32)
    assert alg.update()["weight_penalty"] == pytest.approx(expected, rel=1e-5)

    # 0 switches each term off; both 0: no penalty at all.
    for l1_coef, l2_coef in ((0.0, l2), (l1, 0.0), (0.0, 0.0)):
        alg, env = build(tmp_path, l1_coef=l1_coef, l2_coef=l2_coef, **ONE_MINIBATCH)
        ws = linear_weights(alg.actor.net) + linear_weights(alg.critic.net)
        expected = sum(l1_coef * w.abs().sum().item() + l2_coef * w.pow(2).sum().item() for w in ws)
        rollout(alg, env, steps=32)
        assert alg.update()["weight_penalty"] == pytest.approx(expected, rel=1e-5)
    assert alg.head_weights == [] and expected == 0.0


def test_l1_l2_gradient_is_added_to_the_head_weights_only(tmp_path):
    """Same seed with and without the penalty: the gradients differ by l1 sign(w) + 2 l2 w, biases not."""
    l1, l2 = 1e-3, 1e-2
    grads = {}
    for coefs in ((0.0, 0.0), (l1, l2)):
        alg, env = build(tmp_path, l1_coef=coefs[0], l2_coef=coefs[1], **ONE_MINIBATCH)
        alg.optimizer.step = lambda: None  # keep the parameters where the gradient was taken
        rollout(alg, env, steps=32)
        alg.update()
        named = {f"actor.{n}": p for n, p in alg.actor.named_parameters()}
        named |= {f"critic.{n}": p for n, p in alg.critic.named_parameters()}
        grads[coefs] = {n: (p.detach().clone(), p.grad.clone()) for n, p in named.items()}
    names = set(grads[(0.0, 0.0)])
    matrices = {f"{model}.net.{i}.weight" for model in ("actor", "critic") for i in (1, 3)}
    assert {n for n in names if n.endswith("weight")} == matrices
    for name in names:
        w, plain = grads[(0.0, 0.0)][name]
        _, penalised = grads[(l1, l2)][name]
        extra = l1 * w.sign() + 2 * l2 * w if name.endswith("weight") else torch.zeros_like(w)
        torch.testing.assert_close(penalised - plain, extra, rtol=1e-4, atol=1e-5)


def test_l1_l2_leave_a_free_log_std_and_an_e2e_encoder_alone(tmp_path):
    alg, _ = build(tmp_path, free_log_std=True)
    assert all(p is not alg.actor.distribution.log_std_param for p in alg.head_weights)
    encoder = TinyConvEncoder()
    env = EncodedVecEnv([LaneToyEnv() for _ in range(2)], encoder, FLAT_HEAD, trainable_encoder=True)
    cfg = ppo.rsl_rl_config(ppo.resolve_options(FAST), 2)
    alg = ppo.build_algorithm(cfg, env, FLAT_HEAD, encoder, True, "cpu")
    assert {id(w) for w in alg.head_weights} == {
        id(w) for w in linear_weights(alg.actor.net) + linear_weights(alg.critic.net)
    }
    assert not {id(p) for p in encoder.parameters()} & {id(w) for w in alg.head_weights}


def test_actor_outputs_mean_and_log_std_by_default(tmp_path):
    alg, env = build(tmp_path, init_noise_std=0.3)
    out_layer = linear_weights(alg.actor.net)[-1]
    assert out_layer.shape[0] == 2  # one steering action: mean and log-std
    assert alg.actor.net[-1].bias[1].item() == pytest.approx(math.log(0.3))  # init_noise_std via the bias
    assert not [p for p in alg.actor.distribution.parameters()]  # no free log-std parameter
    obs = env.get_observations()
    raw = alg.actor.net(obs["policy"])
    actions = alg.actor(obs, stochastic_output=True)
    assert actions.shape == (4, 1)
    mean, std = raw[:, :1], raw[:, 1:].exp()
    torch.testing.assert_close(alg.actor.output_mean, mean)
    torch.testing.assert_close(alg.actor.output_std, std)
    assert std.min() != std.max()  # state-dependent
    assert std.flatten().tolist() == pytest.approx([0.3] * 4, rel=0.25)  # small output weights: ~init std
    by_hand = torch.distributions.Normal(mean, std).log_prob(actions).sum(-1)
    torch.testing.assert_close(alg.actor.get_output_log_prob(actions), by_hand)
    torch.testing.assert_close(alg.actor(obs), mean)  # the deterministic policy is the mean
    # The option keeps the state-independent std: one output, one learnable log-std.
    alg, env = build(tmp_path, init_noise_std=0.3, free_log_std=True)
    assert linear_weights(alg.actor.net)[-1].shape[0] == 1
    assert alg.actor.distribution.log_std_param.tolist() == pytest.approx([math.log(0.3)])


def test_critic_output_gain_is_one_by_default(tmp_path):
    """He-normal (fan_in 100) output weights: std 1 / sqrt(100) at gain 1, 0.01 x that at the head's own."""
    alg, _ = build(tmp_path, head=FC_XL_HEAD)
    critic_out, actor_out = linear_weights(alg.critic.net)[-1], linear_weights(alg.actor.net)[-1]
    assert critic_out.shape == (1, 100)
    assert critic_out.std().item() == pytest.approx(1.0 / math.sqrt(100), rel=0.3)
    assert alg.critic.net.fc[-1].bias.abs().max().item() == 0.0
    assert actor_out.std().item() == pytest.approx(0.01 / math.sqrt(100), rel=0.3)  # actor: the head's 0.01
    alg, _ = build(tmp_path, head=FC_XL_HEAD, critic_output_gain=None)
    assert linear_weights(alg.critic.net)[-1].std().item() == pytest.approx(0.01 / math.sqrt(100), rel=0.3)
    alg, _ = build(tmp_path, head=FC_XL_HEAD, critic_output_gain=0.5)
    assert linear_weights(alg.critic.net)[-1].std().item() == pytest.approx(0.5 / math.sqrt(100), rel=0.3)


def test_a_head_without_a_linear_output_layer_is_refused_with_the_way_out(tmp_path):
    def build_tanh_mlp(shape, out_dim):
        return nn.Sequential(nn.Flatten(), nn.Linear(math.prod(shape), out_dim), nn.Tanh())

    head = HeadSpec(name="tanh_out", reduce=flat_reduce, build=build_tanh_mlp)
    with pytest.raises(ValueError, match="head 'tanh_out'.*must end in an nn.Linear with 2 outputs"):
        build(tmp_path, head=head)
    alg, _ = build(tmp_path, head=head, free_log_std=True, critic_output_gain=None)
    assert linear_weights(alg.actor.net)[-1].shape[0] == 1


def test_value_clip_limits_the_value_change_around_the_rollout_value():
    old = torch.zeros(3, 1)
    returns = torch.full((3, 1), -20.0)
    values = torch.tensor([[-5.0], [-15.0], [5.0]], requires_grad=True)
    loss = ppo.clipped_value_loss(values, old, returns, value_clip=10.0)
    # -5: inside the clip (loss 225). -15: clipped to -10, max(25, 100) = 100. +5: inside, 625.
    assert loss.item() == pytest.approx((225 + 100 + 625) / 3)
    loss.backward()
    assert values.grad[1].item() == 0.0  # past the clip in the improving direction: no gradient
    assert ppo.clipped_value_loss(values, old, returns, None).item() == pytest.approx((225 + 25 + 625) / 3)
    # rsl-rl's clip reuses clip_param (0.1): the update could move the value by 0.1 only, loss (19.9)^2.
    small = ppo.clipped_value_loss(torch.tensor([[-15.0]]), torch.zeros(1, 1), torch.full((1, 1), -20.0), 0.1)
    assert small.item() == pytest.approx(19.9**2)


def test_update_adapts_kl_coef_and_reports_the_one_it_used(tmp_path):
    alg, env = build(tmp_path, learning_rate=1e-6)  # tiny steps: KL far below the target
    stats = rollout_and_update(alg, env, steps=32)
    assert stats["kl_coef"] == pytest.approx(0.3)
    assert stats["kl"] < 0.015
    assert alg.kl_coef == pytest.approx(0.15)
    losses = {"surrogate", "value", "entropy", "weight_penalty"}
    assert set(stats) == losses | {"clip_fraction", "kl", "kl_coef"}


def test_kl_penalty_holds_the_policy_closer_to_the_old_one(tmp_path):
    kls = {}
    for kl_coef in (0.0, 1000.0):
        alg, env = build(tmp_path, seed=1, learning_rate=3e-3, kl_coef=kl_coef, clip_param=10.0)
        kls[kl_coef] = rollout_and_update(alg, env, steps=32)["kl"]
    assert kls[1000.0] < 0.5 * kls[0.0]


# -- training -----------------------------------------------------------------------------------------------


def test_learning_signal_on_the_lane_toy(tmp_path):
    """With lr 1e-3 (50x the paper's) the mean episode reward rises clearly within 25 iterations."""
    job, records = make_job(tmp_path, budget=Budget(env_steps=8 * 32 * 25))
    result = ppo.train(job)
    rewards = [r.reward for r in result.episodes]
    k = len(rewards) // 5
    first, last = sum(rewards[:k]) / k, sum(rewards[-k:]) / k
    assert result.iterations == 25
    assert first < -20 and last > first + 12, (first, last)
    assert records == result.episodes


def test_same_seed_gives_identical_curves_and_another_seed_differs(tmp_path):
    def curve(seed: int) -> list[EpisodeRecord]:
        job, _ = make_job(tmp_path / str(seed), seed=seed, budget=Budget(env_steps=8 * 32 * 4))
        return ppo.train(job).episodes

    first = curve(3)
    assert len(first) > 10
    assert curve(3) == first
    assert curve(4) != first


def test_budget_is_checked_between_whole_iterations(tmp_path):
    job, _ = make_job(tmp_path, num_envs=4, budget=Budget(env_steps=100), options={"num_steps_per_env": 16})
    result = ppo.train(job)
    assert (result.iterations, result.env_steps) == (2, 128)  # 64 steps per iteration

    job, _ = make_job(tmp_path, num_envs=4, budget=Budget(episodes=3), env_kwargs={"max_steps": 10})
    result = ppo.train(job)
    assert result.iterations == 1 and len(result.episodes) >= 3


def test_result_extra_and_tensorboard_logs(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    job, _ = make_job(tmp_path, budget=Budget(env_steps=8 * 32 * 2), options={"tensorboard": True})
    result = ppo.train(job)
    assert result.extra["feature_shape"] == [192]
    assert result.extra["batch_size"] == 256 and result.extra["num_mini_batches"] == 4
    assert result.extra["kl_coef"] < 0.3 and result.extra["shared_encoder"] is False
    events = EventAccumulator(str(job.log_dir))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    expected = {"Loss/value", "Loss/surrogate", "Policy/kl", "Policy/kl_coef", "Train/mean_reward"}
    assert expected | {"Train/mean_episode_length", "Episode/reward"} <= tags
    assert [e.step for e in events.Scalars("Policy/kl_coef")] == [256, 512]


# -- e2e: the encoder is trained by the RL loss --------------------------------------------------------------


class CountingEncoder(TinyConvEncoder):
    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def forward(self, clips):
        self.calls += 1
        return super().forward(clips)


@pytest.mark.parametrize("share", [True, False])
def test_e2e_trains_the_jobs_encoder(tmp_path, share):
    options = {"share_encoder": share, "num_steps_per_env": 16}
    job, _ = make_job(tmp_path, e2e=True, num_envs=4, budget=Budget(env_steps=1), options=options)
    job.encoder = CountingEncoder()
    before = [p.detach().clone() for p in job.encoder.parameters()]
    result = ppo.train(job)
    after = list(job.encoder.parameters())
    assert all(not torch.equal(b, a) for b, a in zip(before, after, strict=True))
    assert result.extra["shared_encoder"] is share
    assert result.extra["obs_shape"] == [3, 4, 16, 16] and result.extra["feature_shape"] == [8 * 8 * 8]
    # Calls on the job's encoder in one iteration: a shape probe, 16 rollout steps, 3 epochs x 1 minibatch;
    # shared, also the critic's probe and its bootstrap value; unshared, the critic runs its own copy.
    rollout, bootstrap, updates = 16, 1, 3
    assert job.encoder.calls == (2 + rollout + bootstrap + updates if share else 1 + rollout + updates)


def test_e2e_shared_encoder_parameters_are_in_the_optimizer_once(tmp_path):
    encoder = TinyConvEncoder()
    opts = ppo.resolve_options(FAST)
    env = EncodedVecEnv([LaneToyEnv() for _ in range(2)], encoder, FLAT_HEAD, trainable_encoder=True)
    alg = ppo.build_algorithm(ppo.rsl_rl_config(opts, 2), env, FLAT_HEAD, encoder, True, "cpu")
    params = [p for group in alg.optimizer.param_groups for p in group["params"]]
    assert len({id(p) for p in params}) == len(params)
    assert alg.actor.encoder is alg.critic.encoder is encoder


def test_real_plugins_run_one_iteration(tmp_path):
    """random + avg2d_s and e2e + avg1d_s from the registry, 64 px toy frames, one short iteration each."""
    registry = build_registry()
    for encoder_name, head_name in (("random", "avg2d_s"), ("e2e", "avg1d_s")):
        spec = registry.get("encoder", encoder_name)
        job = TrainJob(
            make_env=lambda i: LaneToyEnv(size=64),
            num_envs=2,
            encoder=spec.build(width=4),
            encoder_spec=spec,
            head=registry.get("head", head_name),
            seed=0,
            budget=Budget(env_steps=1),
            options={**FAST, "num_steps_per_env": 8, "minibatch_size": 8},
            log_dir=tmp_path / encoder_name,
        )
        result = ppo.train(job)
        assert result.iterations == 1 and result.env_steps == 16


@pytest.mark.slow
def test_learning_signal_on_the_highway_env(tmp_path):
    """The real ``highway`` env (32 px, no traffic) + frozen ``random`` encoder (width 8) + ``avg1d_s``.

    A random policy (std 1) steers into the barrier within ~2 s; 40 iterations at lr 1e-3 roughly halve
    the collision rate, quadruple the episode length and raise the mean episode reward by ~8-10 (seeds
    0-2 when written); the thresholds leave about half of that as margin for changes to the env.
    """
    from offenc_bench import RewardCoefficients
    from offenc_bench.suite.routes import load_routes, packaged_route_file

    registry = build_registry()
    routes = load_routes(packaged_route_file())
    env_spec, encoder_spec = registry.get("env", "highway"), registry.get("encoder", "random")
    job = TrainJob(
        make_env=lambda i: env_spec.make(
            routes=[routes[r] for r in ("31", "35", "46")],
            max_steps=100,
            reward=RewardCoefficients(),
            image_size=32,
            traffic=0.0,
        ),
        num_envs=8,
        encoder=encoder_spec.build(width=8),
        encoder_spec=encoder_spec,
        head=registry.get("head", "avg1d_s"),
        seed=0,
        budget=Budget(env_steps=8 * 32 * 40),
        options={**FAST},
        log_dir=tmp_path,
    )
    episodes = ppo.train(job).episodes
    k = len(episodes) // 5

    def mean(records, field):
        return sum(getattr(r, field) for r in records) / len(records)

    first, last = episodes[:k], episodes[-k:]
    assert mean(last, "reward") > mean(first, "reward") + 4
    assert mean(last, "collisions") < mean(first, "collisions") - 0.25
    assert mean(last, "steps") > 2 * mean(first, "steps")


def test_the_recorded_class_names_resolve_to_the_published_classes_and_others_stay_names():
    from offenc_bench.plugin_utils import HeadModel, StateDependentGaussian
    from offenc_bench_plugins.algorithms.ppo import resolve_options, rsl_rl_config, with_published_classes

    cfg = rsl_rl_config(resolve_options({}), num_envs=2)
    assert cfg["actor"]["class_name"] == "offenc_bench.rl.networks:HeadModel"  # recorded as it always was
    resolved = with_published_classes(cfg)
    assert resolved["actor"]["class_name"] is HeadModel and resolved["critic"]["class_name"] is HeadModel
    assert resolved["actor"]["distribution_cfg"]["class_name"] is StateDependentGaussian
    assert resolved["algorithm"]["class_name"] == "offenc_bench_plugins.algorithms.ppo:KLPenaltyPPO"
    assert cfg["actor"]["class_name"] == "offenc_bench.rl.networks:HeadModel"  # the input is not changed
