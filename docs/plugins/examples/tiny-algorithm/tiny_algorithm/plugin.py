"""The ``reinforce`` algorithm: REINFORCE (Williams 1992) on a frozen encoder's features.

The whole loop is :func:`train`::

    seed everything -> N envs (env i first reset with env_seed(seed, i)) -> EncodedVecEnv
        (4-frame stack, one batched call of the frozen encoder, head.reduce: obs {"policy": (N, *features)})
    actor = head.build(features, 2 x actions): the mean and log-std of a Gaussian over the steering
    until the budget is reached (checked between updates), updates of:
        roll out `steps_per_update` steps in every env with sampled actions
        returns-to-go G_t = r_t + gamma G_{t+1}, cut where an episode ended
        advantage = G standardised over the batch (its mean is the baseline)
        loss = -mean(log pi(a_t | x_t) * advantage_t); one Adam step

An episode still running at the end of a rollout is cut there (no critic to bootstrap it): simple, and
biased for long episodes, which is why PPO has a critic. The adapter counts every finished episode and
calls ``job.on_episode``; :class:`TrainResult` returns the same list, the env steps and the final policy
(its mean action), which the harness drives on every route for the evaluation records.

Options (suite ``algorithm: {name: reinforce, options: {...}}``): ``learning_rate`` (1e-3),
``steps_per_update`` (32 steps per env), ``gamma`` (0.9), ``init_log_std`` (-0.5, added to the actor's
log-std output), ``device`` (null: the run's device). The harness may add ``env_workers`` (a suite's
``resources.env_workers``), which goes to the adapter and is no algorithm option.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDict
from torch import nn

from offenc_bench import AlgorithmSpec, TrainJob, TrainResult, hookimpl
from offenc_bench.plugin_utils import (
    OBS_GROUP,
    EncodedVecEnv,
    Option,
    env_seed,
    int_option,
    number_option,
    seed_everything,
    text_option,
    validate_options,
)

NAME = "reinforce"
OPTIONS: dict[str, Option] = {
    "learning_rate": number_option(1e-3, above=0),
    "steps_per_update": int_option(32, 1),
    "gamma": number_option(0.9, 0, 1),
    "init_log_std": number_option(-0.5, -5, 2),
    "device": text_option(None, nullable=True),
}
#: ``AlgorithmSpec.defaults``: a suite's options overlay these, and every result records the merge.
DEFAULTS: dict[str, Any] = {name: option.default for name, option in OPTIONS.items()}
#: What the harness may add to ``job.options`` beside them: ``env_workers`` (the suite's
#: ``resources.env_workers``: step the envs in that many subprocesses). It changes speed, never results.
RUNTIME_OPTIONS = ("env_workers",)


def resolve_options(options: Mapping[str, Any]) -> dict[str, Any]:
    """``AlgorithmSpec.validate``: the harness calls it before any run, so a typo fails in seconds."""
    return validate_options(NAME, OPTIONS, options)


class GaussianActor(nn.Module):
    """The head network's outputs as the mean and log-std of a Gaussian over each action."""

    def __init__(self, network: nn.Module, num_actions: int, init_log_std: float) -> None:
        super().__init__()
        self.network, self.num_actions, self.init_log_std = network, num_actions, init_log_std

    def forward(self, features: torch.Tensor) -> torch.distributions.Normal:
        mean, log_std = self.network(features).split(self.num_actions, dim=1)
        return torch.distributions.Normal(mean, (log_std + self.init_log_std).clamp(-5.0, 2.0).exp())


def returns_to_go(rewards: torch.Tensor, dones: torch.Tensor, gamma: float) -> torch.Tensor:
    """``(T, N)`` discounted returns of ``(T, N)`` rewards, restarting after each ``done`` step."""
    returns, running = torch.zeros_like(rewards), torch.zeros_like(rewards[0])
    for t in reversed(range(rewards.shape[0])):
        running = rewards[t] + gamma * running * (~dones[t])
        returns[t] = running
    return returns


def train(job: TrainJob) -> TrainResult:
    """Train the job's head with REINFORCE until ``job.budget`` is reached."""
    opts = resolve_options({k: v for k, v in job.options.items() if k not in RUNTIME_OPTIONS})
    env_workers = min(int(job.options.get("env_workers") or 0), job.num_envs)
    if job.encoder_spec.trainable:
        raise ValueError(f"reinforce trains the head only; encoder {job.encoder_spec.name!r} is trained by "
                         "the RL loss (e2e): run it with ppo")
    if job.budget.episodes is None and job.budget.env_steps is None:
        raise ValueError("the budget sets neither episodes nor env_steps; training would never stop")
    device = opts["device"] or job.device
    seed_everything(job.seed)  # before anything draws random numbers: networks and action noise
    env = EncodedVecEnv([job.make_env(i) for i in range(job.num_envs)], job.encoder, job.head,
                        seeds=[env_seed(job.seed, i) for i in range(job.num_envs)], device=device,
                        on_episode=job.on_episode, observation=job.encoder_spec.observation,
                        env_workers=env_workers)
    try:
        actor = GaussianActor(job.head.build(env.obs_shape, 2 * env.num_actions), env.num_actions,
                              opts["init_log_std"]).to(device)
        optimizer = torch.optim.Adam(actor.parameters(), lr=opts["learning_rate"])
        obs, updates, loss = env.get_observations()[OBS_GROUP], 0, torch.tensor(0.0)
        while not job.budget.reached(len(env.episodes), env.total_steps):
            features, actions, rewards, dones = [], [], [], []
            for _ in range(opts["steps_per_update"]):
                with torch.no_grad():
                    action = actor(obs).sample()
                next_obs, reward, done, _ = env.step(action)  # the adapter clips actions to [-1, 1]
                features.append(obs)
                actions.append(action)
                rewards.append(reward)
                dones.append(done.bool())
                obs = next_obs[OBS_GROUP]
            returns = returns_to_go(torch.stack(rewards), torch.stack(dones), opts["gamma"]).flatten()
            advantages = (returns - returns.mean()) / (returns.std(correction=0) + 1e-8)
            log_prob = actor(torch.cat(features)).log_prob(torch.cat(actions)).sum(dim=1)
            loss = -(log_prob * advantages).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            updates += 1
    finally:
        env.close()
    actor.eval()

    def policy(observations: TensorDict) -> torch.Tensor:
        """The final policy's mean steering, no exploration noise: ``(N, num_actions)``."""
        with torch.no_grad():
            return actor(observations[OBS_GROUP].to(device)).mean

    return TrainResult(
        episodes=list(env.episodes),  # the same records, in the same order, as on_episode saw
        env_steps=env.total_steps,
        iterations=updates,
        policy=policy,
        extra={"final_loss": float(loss.detach()), "batch_size": job.num_envs * opts["steps_per_update"]},
    )


SPEC = AlgorithmSpec(name=NAME, train=train, defaults=DEFAULTS, validate=resolve_options,
                     description="REINFORCE with a Gaussian steering policy on the head (example)")


@hookimpl
def register_algorithms(register) -> None:
    register(SPEC)
