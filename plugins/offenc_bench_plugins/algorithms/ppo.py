"""PPO as in the paper: rsl-rl's PPO computing RLlib's PPO loss (the paper trained with RLlib).

The whole training loop is :func:`train`, readable top to bottom (CleanRL-style, rsl-rl's runner is not
used: it would record git diffs of the repository that contains rsl_rl, and it prints)::

    seed everything -> N envs (env i reset with seed*1000+i) -> EncodedVecEnv (frame stack + batched encoder)
    -> actor = head.build(features, 2 x actions) + Gaussian, critic = head.build(features, 1)
                                                                            (rl/networks.py)
    -> until the budget is reached, whole iterations of:
         rollout num_steps_per_env steps in every env   (alg.act / env.step / alg.process_env_step)
         GAE returns                                     (alg.compute_returns)
         num_learning_epochs x num_mini_batches updates  (KLPenaltyPPO.update), then adapt kl_coef

Loss per minibatch (RLlib's PPO, which the paper's hyperparameters come from; means over the minibatch)::

    loss = -min(r A, clip(r, 1 - clip_param, 1 + clip_param) A)
           + value_loss_coef * clip((V - R)^2, 0, value_clip)
           + kl_coef * KL(pi_old || pi) - entropy_coef * H(pi)
           + l1_coef * sum|w| + l2_coef * sum w^2          (w: the head networks' weights, see below)

after each iteration (all epochs), with the mean KL over every SGD step of every epoch: > 2 kl_target ->
kl_coef *= 1.5, < kl_target / 2 -> kl_coef *= 0.5. Advantages are standardised over the whole batch
(rsl-rl's default, as RLlib does). The learning rate is fixed. Minibatches are reshuffled every epoch.

**One RLlib release in every term: Ray 2.9.0, its default (old) API stack** (wheel commit 9be5a16e;
``rllib/algorithms/ppo/ppo.py`` ``training_step``, ``ppo_torch_policy.py``, ``policy/torch_mixins.py``
``KLCoeffMixin.update_kl``): value loss ``clamp((V - R)^2, 0, vf_clip_param)``; KL(old || new) averaged over
the minibatch, in the loss when ``kl_coeff > 0``; the KL statistic of the update is the mean over every
minibatch of every epoch (``multi_gpu_train_one_step`` feeds each one to a ``LearnerInfoBuilder``, whose
``finalize`` averages them all); the coefficient adapts once per iteration; advantages standardised over the
train batch (``standardize_fields``). The other releases' terms stay options: Ray 1.10 clipped the value
change around the old prediction (``value_clip_mode: ppo2``; its KL statistic is Ray 2.9's, although its
``do_minibatch_sgd`` docstring says "the last SGD epoch"); Ray 2.40's new stack adapts on the last
minibatch's KL (``kl_statistic: last_minibatch``, logged with ``window=1``); this plugin before 2026-12-24
used the last epoch's mean (``kl_statistic: last_epoch``).

The value loss is RLlib's (``vf_clip_param``): it clamps the *squared error* at ``value_clip``, so a sample
whose |V - R| exceeds sqrt(value_clip) (3.16 for the paper's 10) gives the critic no gradient. RLlib's
``rllib/algorithms/ppo/ppo_torch_policy.py`` (``PPOTorchPolicy.loss``) and
``rllib/algorithms/ppo/torch/ppo_torch_learner.py`` (``compute_loss_for_module``) both compute
``vf_loss = torch.pow(value_fn_out - VALUE_TARGETS, 2.0)``,
``vf_loss_clipped = torch.clamp(vf_loss, 0, vf_clip_param)`` and add ``vf_loss_coeff * vf_loss_clipped``.
``value_clip_mode: ppo2`` instead clips the change of V around the rollout's value (the PPO2 / rsl-rl
rule, this plugin's behaviour before): ``max((V - R)^2, (V_old + clip(V - V_old, -c, c) - R)^2)``.

The L1/L2 penalties (the paper regularises its heads but gives no coefficients; ours are our choice) sum
over the weight matrices and conv kernels of the actor's and the critic's head networks: not their biases,
not a state-independent log-std (``free_log_std: true``) and not a trainable e2e encoder. With the default
``free_log_std: false`` the log-std rows of the actor's output layer are head weights and are included.

The actor's network outputs mean and log-std of the steering action (RLlib's ``DiagGaussian`` with
``free_log_std: false``); ``init_noise_std`` sets the initial std through the log-std output's bias. The
critic's output layer is re-drawn with gain ``critic_output_gain`` (1, as RLlib's value branch,
``normc_initializer(1.0)`` in ``rllib/models/torch/fcnet.py``); the actor's keeps the head's init (the
built-in heads scale it by 0.01, as RLlib's ``normc_initializer(0.01)`` logits layer).

Each of these four is one option away from this plugin's earlier PPO; all four together reproduce it
exactly (same seed, same numbers): ``value_clip_mode: ppo2``, ``l1_coef: 0``, ``l2_coef: 0``,
``free_log_std: true``, ``critic_output_gain: null``.

The e2e baseline (``encoder_spec.trainable``): observations are the uint8 4-frame clips and the encoder
is trained by the PPO loss. With ``share_encoder`` (the default) actor and critic use one encoder
(RLlib's ``vf_share_layers``, the usual choice for pixel PPO): it runs once per batch for both, so it costs
half of two encoders, and it learns from the policy and the value loss together. ``share_encoder: false``
gives the critic its own copy (twice the encoder compute).

Options (``algorithm.options`` in a suite; defaults are the paper's):

======================= ============ ====================================================================
option                  default      meaning
======================= ============ ====================================================================
``num_steps_per_env``   64           rollout steps per env and iteration (10 envs x 64 = batch 640)
``minibatch_size``      128          samples per minibatch; num_mini_batches = round(batch / this) (5)
``num_learning_epochs`` 3            passes over the batch per iteration
``clip_param``          0.1          PPO ratio clip
``value_clip``          10.0         value-loss clip size (``vf_clip_param``); null: no clip
``value_clip_mode``     ``rllib``    ``rllib``: clamp (V - R)^2 at value_clip; ``ppo2``: clip V - V_old
``value_loss_coef``     1.0          weight of the value loss
``l1_coef``             1e-5         L1 penalty on the head networks' weights (our choice); 0: off
``l2_coef``             1e-4         L2 penalty (sum of squares) on the same weights (our choice); 0: off
``kl_coef``             0.3          initial KL-penalty coefficient (adapted after every update)
``kl_target``           0.03         target KL of the adaptation rule
``kl_statistic``        all_steps    KL the rule sees: ``all_steps`` (Ray 2.9), ``last_epoch``, ``last_minibatch``
``gamma``               0.9          discount
``lam``                 0.95         GAE lambda
``entropy_coef``        0.0          entropy bonus
``learning_rate``       2e-5         Adam learning rate (fixed schedule)
``max_grad_norm``       null         global gradient-norm clip; null: none (RLlib's default grad_clip)
``init_noise_std``      1.0          initial std of the Gaussian policy
``free_log_std``        false        false: the actor outputs mean and log-std; true: one output plus a
                                     learnable state-independent log-std (rsl-rl's GaussianDistribution)
``critic_output_gain``  1.0          gain of the critic's output-layer init; null: the head's own (0.01)
``share_encoder``       true         e2e only: actor and critic share the trainable encoder
``tensorboard``         true         write TensorBoard logs into the run's log_dir
``device``              null         torch device; null: the job's device
``algorithm_class``     (this)       rsl-rl algorithm ``"module:Class"`` (a KLPenaltyPPO subclass)
``model_class``         HeadModel    rsl-rl model ``"module:Class"`` for actor and critic
======================= ============ ====================================================================

``pipeline`` (``auto``, ``sequential``, ``overlapped``; default ``auto`` or ``$OFFENC_BENCH_PIPELINE``) says how
the rollout steps its envs: ``overlapped`` steps and encodes half of them in a forked worker process beside
the other half (frozen encoders on the CPU with >= 4 envs; same episodes for a seed). ``auto`` picks,
where both are possible, the faster on this machine, measured once per setting on throwaway envs and
cached (:mod:`offenc_bench.rl.pipeline_choice`; the rates go into the result's ``extra.pipeline_rates``).
It changes speed, not results, so it is not in ``DEFAULTS`` and never in a run's id; a suite cannot set it
(use the environment variable).
"""

from __future__ import annotations

import os

os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")  # rsl_rl's logger imports GitPython; no git needed here

import contextlib
import copy
import json
import signal
import threading
import time
import warnings
from collections import deque
from collections.abc import Iterable, Iterator, Mapping
from itertools import chain
from pathlib import Path
from typing import Any

import torch
from rsl_rl.algorithms import PPO
from rsl_rl.storage import RolloutStorage
from rsl_rl.utils import resolve_class, resolve_optimizer
from tensordict import TensorDict
from torch import nn

from offenc_bench import AlgorithmSpec, Budget, EpisodeRecord, HeadSpec, TrainJob, TrainResult, hookimpl
from offenc_bench.plugin_utils import (
    OBS_GROUP,
    PIPELINES,
    EncodedVecEnv,
    HeadModel,
    Option,
    ResumeMismatch,
    StateDependentGaussian,
    check_value,
    choice_option,
    choose_by_measurement,
    env_seed,
    flag_option,
    global_rng_state,
    int_option,
    load_state,
    number_option,
    overlap_obstacles,
    save_state,
    seed_everything,
    set_global_rng_state,
    text_option,
    validate_options,
)

#: The published actor-critic classes under the ``module:Class`` names the options and results record (the
#: names stay as they were, since options are part of every run id); :func:`build_algorithm` hands rsl-rl
#: the classes imported from plugin_utils, so no name reaches into a core module at run time.
PUBLISHED_CLASSES: dict[str, type] = {
    "offenc_bench.rl.networks:HeadModel": HeadModel,
    "offenc_bench.rl.networks:StateDependentGaussian": StateDependentGaussian,
}

#: ``value_clip_mode`` values: RLlib's clamp of the squared error, or PPO2's clip of the value change.
VALUE_CLIP_MODES = ("rllib", "ppo2")
#: ``kl_statistic`` values: which minibatches' KL the adaptive rule sees after an iteration (see
#: :func:`iteration_kl`): every SGD step of every epoch (Ray 1.10 and Ray 2.x's old API stack), the last
#: epoch's (this plugin before 2026-12-24), or the last minibatch alone (Ray 2.40's new API stack).
KL_STATISTICS = ("all_steps", "last_epoch", "last_minibatch")

#: The paper's PPO hyperparameters plus harness settings (documented in the module docstring): what each
#: allows, and its default.
OPTIONS: dict[str, Option] = {
    "num_steps_per_env": int_option(64, 1),
    "minibatch_size": int_option(128, 1),
    "num_learning_epochs": int_option(3, 1),
    "clip_param": number_option(0.1, above=0),
    "value_clip": number_option(10.0, above=0, nullable=True),
    "value_clip_mode": choice_option("rllib", VALUE_CLIP_MODES),
    "value_loss_coef": number_option(1.0, 0),
    "l1_coef": number_option(1e-5, 0),
    "l2_coef": number_option(1e-4, 0),
    "kl_coef": number_option(0.3, 0),
    "kl_target": number_option(0.03, above=0),
    "kl_statistic": choice_option("all_steps", KL_STATISTICS),
    "gamma": number_option(0.9, 0, 1),
    "lam": number_option(0.95, 0, 1),
    "entropy_coef": number_option(0.0, 0),
    "learning_rate": number_option(2e-5, above=0),
    "max_grad_norm": number_option(None, above=0, nullable=True),
    "init_noise_std": number_option(1.0, above=0),
    "free_log_std": flag_option(False),
    "critic_output_gain": number_option(1.0, above=0, nullable=True),
    "share_encoder": flag_option(True),
    "tensorboard": flag_option(True),
    "device": text_option(None, nullable=True),
    "algorithm_class": text_option("offenc_bench_plugins.algorithms.ppo:KLPenaltyPPO"),
    "model_class": text_option("offenc_bench.rl.networks:HeadModel"),
}
DEFAULTS: dict[str, Any] = {name: option.default for name, option in OPTIONS.items()}

#: Options that change how fast a run goes, never what it computes: not in ``DEFAULTS``, so they stay out
#: of suites' resolved configs and run ids. ``pipeline``: ``"auto"`` (the faster of the two where both are
#: possible, by measurement, else sequential), ``"sequential"`` or ``"overlapped"`` (an error where impossible); see
#: :class:`~offenc_bench.rl.vecenv.EncodedVecEnv`. Its default can be set with ``OFFENC_BENCH_PIPELINE``.
#: ``env_workers``: step the envs in that many forked subprocesses (0: in this process); the harness sets
#: it from the suite's ``resources.env_workers``; with it the pipeline is sequential (encoding in one batch).
#: ``save_every_s``: seconds between two saves of the resumable state (``TrainJob.state_file``; 0: after
#: every iteration; default ``$OFFENC_BENCH_SAVE_EVERY_S`` or 300); a SIGTERM saves at the end of the
#: iteration under way as well, then ends the process as the signal would have.
RUNTIME_DEFAULTS: dict[str, Any] = {"pipeline": "auto", "env_workers": 0, "save_every_s": 300.0}
PIPELINE_ENV_VAR = "OFFENC_BENCH_PIPELINE"
SAVE_EVERY_ENV_VAR = "OFFENC_BENCH_SAVE_EVERY_S"
#: Unset runtime options stay None, so ``$OFFENC_BENCH_PIPELINE`` can stand in for ``pipeline``.
RUNTIME_OPTIONS: dict[str, Option] = {
    "pipeline": choice_option(None, ("auto", *PIPELINES), nullable=True),
    "env_workers": int_option(None, 0, nullable=True, note="(0: step the envs in this process)"),
    "save_every_s": number_option(None, 0, nullable=True),
}

#: How many recent episodes the TensorBoard ``Train/mean_*`` curves average (rsl-rl's convention).
LOG_WINDOW = 100


# -- the PPO variant -----------------------------------------------------------------------------------------


def iteration_kl(kls: list[list[float]], statistic: str = "all_steps") -> float:
    """The KL the adaptive rule sees after one iteration, from ``kls[epoch][minibatch]`` (each the mean KL
    of one minibatch before its SGD step).

    ``all_steps``: the mean over every minibatch of every epoch, RLlib 2.9's old API stack
    (``multi_gpu_train_one_step`` adds every minibatch's stats to a ``LearnerInfoBuilder``, whose
    ``finalize`` takes their ``np.nanmean``; Ray 1.10 does the same); ``last_epoch``: the last epoch's
    minibatches; ``last_minibatch``: the last one (Ray 2.40's new stack logs the KL with ``window=1``).
    """
    if statistic == "all_steps":
        values = [kl for epoch in kls for kl in epoch]
    elif statistic == "last_epoch":
        values = kls[-1]
    elif statistic == "last_minibatch":
        values = kls[-1][-1:]
    else:
        check_value("ppo", "kl_statistic", OPTIONS["kl_statistic"], statistic)
        raise AssertionError(statistic)  # unreachable
    return sum(values) / len(values)


def adapt_kl_coef(kl_coef: float, mean_kl: float, kl_target: float) -> float:
    """RLlib's rule: x1.5 when the KL overshoots twice the target, x0.5 when it is under half of it."""
    if mean_kl > 2.0 * kl_target:
        return kl_coef * 1.5
    if mean_kl < 0.5 * kl_target:
        return kl_coef * 0.5
    return kl_coef


def rllib_value_loss(values: torch.Tensor, returns: torch.Tensor, value_clip: float | None) -> torch.Tensor:
    """RLlib's: mean of ``clamp((V - R)^2, 0, c)``; plain MSE when ``c`` is None.

    A sample whose squared error is past ``c`` contributes ``c`` and no gradient (RLlib's
    ``vf_loss_clipped``, see the module docstring).
    """
    losses = (values - returns).pow(2)
    if value_clip is None:
        return losses.mean()
    return losses.clamp(0.0, value_clip).mean()


def clipped_value_loss(
    values: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor, value_clip: float | None
) -> torch.Tensor:
    """PPO2's: mean of ``max((V - R)^2, (V_old + clip(V - V_old, -c, c) - R)^2)``; MSE when ``c`` is None.

    The clip range is separate from the policy's ``clip_param`` (rsl-rl reuses ``clip_param`` for both,
    which with the paper's 0.1 would freeze a critic whose targets are tens of reward units away).
    """
    losses = (values - returns).pow(2)
    if value_clip is None:
        return losses.mean()
    clipped = old_values + (values - old_values).clamp(-value_clip, value_clip)
    return torch.max(losses, (clipped - returns).pow(2)).mean()


def value_loss(
    values: torch.Tensor,
    old_values: torch.Tensor,
    returns: torch.Tensor,
    value_clip: float | None,
    mode: str = "rllib",
) -> torch.Tensor:
    """The value loss of ``value_clip_mode`` ``mode``: :func:`rllib_value_loss` or :func:`clipped_value_loss`.

    ``old_values`` (the rollout's V) is used by ``ppo2`` only.
    """
    if mode == "rllib":
        return rllib_value_loss(values, returns, value_clip)
    if mode == "ppo2":
        return clipped_value_loss(values, old_values, returns, value_clip)
    check_value("ppo", "value_clip_mode", OPTIONS["value_clip_mode"], mode)
    raise AssertionError(mode)  # unreachable: check_value refused every other mode


def weight_penalty(weights: Iterable[torch.Tensor], l1_coef: float, l2_coef: float) -> torch.Tensor:
    """``l1_coef * sum|w| + l2_coef * sum w^2`` over every element of every tensor in ``weights``."""
    weights = list(weights)
    penalty = torch.zeros((), device=weights[0].device if weights else None)
    if l1_coef:  # a zero coefficient adds nothing, not even a zero-times-sum graph
        penalty = penalty + l1_coef * sum(w.abs().sum() for w in weights)
    if l2_coef:
        penalty = penalty + l2_coef * sum(w.pow(2).sum() for w in weights)
    return penalty


class KLPenaltyPPO(PPO):
    """rsl-rl's PPO with RLlib's loss: adaptive KL penalty, value clip of its own size, L1/L2 on the heads.

    Uses rsl-rl's rollout storage, ``act``/``process_env_step`` bookkeeping, time-out bootstrapping and GAE
    (``compute_returns``); replaces ``update``. Models are :class:`offenc_bench.rl.networks.HeadModel` (or
    anything with its ``encode(obs)``, ``forward(..., features=)`` and, for the L1/L2 penalties,
    ``head_weights()``); when actor and critic hold the same encoder module it runs once per batch and the
    optimizer holds its parameters once.
    Feed-forward, single-device only (no RND, symmetry, recurrent models or multi-GPU).
    """

    def __init__(
        self,
        actor: nn.Module,
        critic: nn.Module,
        storage: RolloutStorage,
        *,
        kl_coef: float = 0.3,
        kl_target: float = 0.03,
        kl_statistic: str = "all_steps",
        value_clip: float | None = 10.0,
        value_clip_mode: str = "rllib",
        l1_coef: float = 0.0,
        l2_coef: float = 0.0,
        max_grad_norm: float | None = None,
        learning_rate: float = 2e-5,
        optimizer: str = "adam",
        **kwargs: Any,
    ) -> None:
        for unsupported in ("rnd_cfg", "symmetry_cfg", "multi_gpu_cfg"):
            if kwargs.get(unsupported):
                raise ValueError(f"KLPenaltyPPO does not support {unsupported}")
        if actor.is_recurrent or critic.is_recurrent:
            raise ValueError("KLPenaltyPPO supports feed-forward models only")
        check_value("ppo", "value_clip_mode", OPTIONS["value_clip_mode"], value_clip_mode)
        check_value("ppo", "kl_statistic", OPTIONS["kl_statistic"], kl_statistic)
        with warnings.catch_warnings():  # the base class lists a shared encoder twice; we rebuild it below
            warnings.filterwarnings("ignore", message="optimizer contains a parameter group with duplicate")
            super().__init__(
                actor,
                critic,
                storage,
                learning_rate=learning_rate,
                optimizer=optimizer,
                schedule="fixed",  # the paper's lr is fixed; the KL is controlled by the penalty instead
                desired_kl=None,
                **kwargs,
            )
        self.kl_coef = kl_coef
        self.kl_target = kl_target
        self.kl_statistic = kl_statistic
        self.value_clip = value_clip
        self.value_clip_mode = value_clip_mode
        self.l1_coef = l1_coef
        self.l2_coef = l2_coef
        self.max_grad_norm = max_grad_norm
        encoder = getattr(self.actor, "encoder", None)
        self.shared_encoder = encoder is not None and encoder is getattr(self.critic, "encoder", None)
        self.params = _unique(chain(self.actor.parameters(), self.critic.parameters()))
        self.head_weights = _head_weights(self.actor, self.critic) if l1_coef or l2_coef else []
        self.optimizer = resolve_optimizer(optimizer)(self.params, lr=learning_rate)

    def act(self, obs: TensorDict) -> torch.Tensor:
        """Sample actions and record the transition (rsl-rl's ``act``, encoding a shared encoder once)."""
        actor_features, critic_features = self._features(obs)
        t = self.transition
        t.hidden_states = (None, None)
        t.actions = self.actor(obs, stochastic_output=True, features=actor_features).detach()
        t.values = self.critic(obs, features=critic_features).detach()
        t.actions_log_prob = self.actor.get_output_log_prob(t.actions).detach()
        t.distribution_params = tuple(p.detach() for p in self.actor.output_distribution_params)
        t.observations = obs
        return t.actions

    def update(self) -> dict[str, float]:
        """Optimise on the stored rollout, adapt ``kl_coef``, clear the storage; return mean statistics.

        ``kl`` is the KL the adaptive rule saw (:func:`iteration_kl` of ``kl_statistic``); ``kl_coef`` is the
        coefficient this update used (the adapted one is ``self.kl_coef``).
        """
        totals = {"surrogate": 0.0, "value": 0.0, "entropy": 0.0, "weight_penalty": 0.0, "clip_fraction": 0.0}
        updates = 0
        kls: list[list[float]] = []
        for _ in range(self.num_learning_epochs):
            kls.append([])
            # One generator call per epoch draws a fresh permutation, so minibatches differ between epochs.
            for batch in self.storage.mini_batch_generator(self.num_mini_batches, num_epochs=1):
                stats = self._update_minibatch(batch)
                for key in totals:
                    totals[key] += stats[key]
                kls[-1].append(stats["kl"])
                updates += 1
        mean_kl = iteration_kl(kls, self.kl_statistic)
        used_kl_coef = self.kl_coef
        self.kl_coef = adapt_kl_coef(self.kl_coef, mean_kl, self.kl_target)
        self.storage.clear()
        return {**{k: v / updates for k, v in totals.items()}, "kl": mean_kl, "kl_coef": used_kl_coef}

    def _update_minibatch(self, batch: RolloutStorage.Batch) -> dict[str, float]:
        actor_features, critic_features = self._features(batch.observations)
        self.actor(batch.observations, stochastic_output=True, features=actor_features)
        log_prob = self.actor.get_output_log_prob(batch.actions)
        values = self.critic(batch.observations, features=critic_features)
        kl = self.actor.get_kl_divergence(
            batch.old_distribution_params, self.actor.output_distribution_params
        ).mean()
        entropy = self.actor.output_entropy.mean()

        ratio = torch.exp(log_prob - batch.old_actions_log_prob.squeeze(-1))
        advantages = batch.advantages.squeeze(-1)
        clipped_ratio = ratio.clamp(1.0 - self.clip_param, 1.0 + self.clip_param)
        surrogate = -torch.min(ratio * advantages, clipped_ratio * advantages).mean()
        v_loss = value_loss(values, batch.values, batch.returns, self.value_clip, self.value_clip_mode)
        loss = surrogate + self.value_loss_coef * v_loss + self.kl_coef * kl - self.entropy_coef * entropy
        penalty = torch.zeros(())
        if self.head_weights:  # skipped when both coefficients are 0: the loss is then today's exactly
            penalty = weight_penalty(self.head_weights, self.l1_coef, self.l2_coef)
            loss = loss + penalty

        self.optimizer.zero_grad()
        loss.backward()
        if self.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(self.params, self.max_grad_norm)
        self.optimizer.step()
        return {
            "surrogate": surrogate.item(),
            "value": v_loss.item(),
            "entropy": entropy.item(),
            "weight_penalty": penalty.item(),
            "kl": kl.item(),
            "clip_fraction": ((ratio - 1.0).abs() > self.clip_param).float().mean().item(),
        }

    def _features(self, obs: TensorDict) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """Precomputed head inputs for (actor, critic): one encoder pass when it is shared, else None."""
        if not self.shared_encoder:
            return None, None
        features = self.actor.encode(obs)
        return features, features


def _head_weights(actor: nn.Module, critic: nn.Module) -> list[nn.Parameter]:
    """The weights the L1/L2 penalties act on: each model's ``head_weights()``, each tensor once."""
    for name, model in (("actor", actor), ("critic", critic)):
        if not hasattr(model, "head_weights"):
            raise ValueError(
                f"l1_coef/l2_coef need the {name} model to have head_weights() "
                f"({type(model).__name__} has not); set both to 0 for this model_class"
            )
    return _unique(chain(actor.head_weights(), critic.head_weights()))


def _unique(params: Iterable[nn.Parameter]) -> list[nn.Parameter]:
    seen: dict[int, nn.Parameter] = {}
    for p in params:
        seen.setdefault(id(p), p)
    return list(seen.values())


# -- options and rsl-rl config -------------------------------------------------------------------------------


def resolve_options(options: Mapping[str, Any]) -> dict[str, Any]:
    """:data:`OPTIONS` and :data:`RUNTIME_OPTIONS` overlaid with ``options`` and validated; a bad key or
    value raises ``ValueError`` (the wording of :mod:`offenc_bench.options`)."""
    opts = validate_options("ppo", {**OPTIONS, **RUNTIME_OPTIONS}, options)
    for name in ("algorithm_class", "model_class"):
        if ":" not in opts[name]:
            raise ValueError(f"ppo option {name!r} must be a 'module:Class' string, got {opts[name]!r}")
    return opts


def num_mini_batches(batch_size: int, minibatch_size: int) -> int:
    """Minibatches per epoch so each holds about ``minibatch_size`` samples (at least one)."""
    return max(1, round(batch_size / minibatch_size))


def rsl_rl_config(opts: Mapping[str, Any], num_envs: int) -> dict[str, Any]:
    """The rsl-rl (5.x) train config for these options: plain data only, so results can record it."""
    return {
        "num_steps_per_env": opts["num_steps_per_env"],
        "obs_groups": {"actor": [OBS_GROUP], "critic": [OBS_GROUP]},
        "algorithm": {
            "class_name": opts["algorithm_class"],
            "num_learning_epochs": opts["num_learning_epochs"],
            "num_mini_batches": num_mini_batches(
                num_envs * opts["num_steps_per_env"], opts["minibatch_size"]
            ),
            "clip_param": opts["clip_param"],
            "value_clip": opts["value_clip"],
            "value_clip_mode": opts["value_clip_mode"],
            "value_loss_coef": opts["value_loss_coef"],
            "l1_coef": opts["l1_coef"],
            "l2_coef": opts["l2_coef"],
            "kl_coef": opts["kl_coef"],
            "kl_target": opts["kl_target"],
            "kl_statistic": opts["kl_statistic"],
            "gamma": opts["gamma"],
            "lam": opts["lam"],
            "entropy_coef": opts["entropy_coef"],
            "learning_rate": opts["learning_rate"],
            "max_grad_norm": opts["max_grad_norm"],
            "optimizer": "adam",
        },
        "actor": {"class_name": opts["model_class"], "distribution_cfg": distribution_cfg(opts)},
        "critic": {"class_name": opts["model_class"], "output_gain": opts["critic_output_gain"]},
    }


def distribution_cfg(opts: Mapping[str, Any]) -> dict[str, Any]:
    """The actor's Gaussian: log-std as a second network output (RLlib's default) or a free parameter."""
    if opts["free_log_std"]:
        return {
            "class_name": "rsl_rl.modules:GaussianDistribution",
            "init_std": opts["init_noise_std"],
            "std_type": "log",  # a log-std cannot go negative, so no clamping at 1e-6 is ever hit
        }
    return {
        "class_name": "offenc_bench.rl.networks:StateDependentGaussian",
        "init_std": opts["init_noise_std"],
    }


def with_published_classes(cfg: Any) -> Any:
    """``cfg`` with every ``class_name`` that :data:`PUBLISHED_CLASSES` names replaced by that class (a copy;
    rsl-rl takes a class as well as a name). Other names (a user's ``"module:Class"``) stay for rsl-rl."""
    if isinstance(cfg, Mapping):
        return {key: (PUBLISHED_CLASSES.get(value, value) if key == "class_name" and isinstance(value, str)
                      else with_published_classes(value)) for key, value in cfg.items()}
    return cfg


def build_algorithm(
    cfg: Mapping[str, Any],
    env: EncodedVecEnv,
    head: HeadSpec,
    encoder: nn.Module | None,
    share_encoder: bool,
    device: str,
) -> KLPenaltyPPO:
    """Actor, critic, storage and algorithm from an rsl-rl config; ``class_name`` entries pick the classes.

    Live objects (the head, a trainable ``encoder``) are passed to the model constructors directly rather
    than through the config, which rsl-rl deep-copies: a copy would train a different encoder than the
    job's. The critic gets the same encoder (``share_encoder``) or its own copy.
    """
    cfg = with_published_classes(cfg)
    alg_class, alg_cfg = resolve_class(cfg["algorithm"])
    actor_class, actor_cfg = resolve_class(cfg["actor"])
    critic_class, critic_cfg = resolve_class(cfg["critic"])
    obs = env.get_observations()
    groups = cfg["obs_groups"]
    critic_encoder = encoder if share_encoder or encoder is None else copy.deepcopy(encoder)
    actor = actor_class(obs, groups, "actor", env.num_actions, head=head, encoder=encoder, **actor_cfg)
    critic = critic_class(obs, groups, "critic", 1, head=head, encoder=critic_encoder, **critic_cfg)
    storage = RolloutStorage("rl", env.num_envs, cfg["num_steps_per_env"], obs, [env.num_actions], device)
    return alg_class(actor.to(device), critic.to(device), storage, device=device, **alg_cfg)


# -- the training loop ---------------------------------------------------------------------------------------


def train(job: TrainJob) -> TrainResult:
    """Train the job's head (and, for ``e2e``, its encoder) with PPO until ``job.budget`` is reached."""
    opts = resolve_options(job.options)
    if job.budget.episodes is None and job.budget.env_steps is None:
        raise ValueError("the budget sets neither episodes nor env_steps; training would never stop")
    device = opts["device"] or job.device
    trainable = job.encoder_spec.trainable
    seed_everything(job.seed)  # before anything draws random numbers: envs, networks, action noise

    writer = _summary_writer(job) if opts["tensorboard"] else None

    def on_episode(record: EpisodeRecord) -> None:
        job.on_episode(record)
        if writer is not None:
            writer.add_scalar("Episode/reward", record.reward, record.episode)
            writer.add_scalar("Episode/steps", record.steps, record.episode)

    cfg = rsl_rl_config(opts, job.num_envs)
    saver = ResumePoint.for_job(job, cfg, opts.get("save_every_s"))
    resume = saver.load() if saver is not None else None
    pipeline = choose_pipeline(opts.get("pipeline"))
    env_workers = min(int(opts["env_workers"] or 0), job.num_envs)
    start = time.perf_counter()
    envs = [job.make_env(i) for i in range(job.num_envs)]
    rates: dict[str, float] = {}
    measuring_s = 0.0  # not part of the run's own steps/s
    if pipeline == "auto":  # subprocess envs encode in one batch here, so they never overlap
        if env_workers or overlap_obstacles(job.num_envs, trainable, device):
            pipeline = "sequential"
        else:  # both are possible: the faster on this machine, measured once per setting on throwaway envs
            began = time.perf_counter()
            pipeline, rates, _ = choose_by_measurement(
                lambda: [job.make_env(i) for i in range(job.num_envs)], job.encoder, job.head,
                pipeline_setting(job, envs[0]), observation=job.encoder_spec.observation)
            measuring_s = time.perf_counter() - began
    env: EncodedVecEnv | None = None
    try:
        env = EncodedVecEnv(
            envs,
            job.encoder,
            job.head,
            trainable_encoder=trainable,
            seeds=[env_seed(job.seed, i) for i in range(job.num_envs)],
            device=device,
            on_episode=on_episode,
            pipeline=pipeline,
            observation=job.encoder_spec.observation,
            env_workers=env_workers,
            resume=resume["env"] if resume is not None else None,
        )
    except ResumeMismatch as mismatch:
        for each in envs:
            each.close()
        if writer is not None:
            writer.close()
        warnings.warn(f"{saver.path}: {mismatch}; the run starts again from the beginning", stacklevel=2)
        saver.discard()
        return train(job)
    try:
        alg = build_algorithm(
            cfg, env, job.head, job.encoder if trainable else None, opts["share_encoder"], device
        )
        iterations = 0
        if resume is not None:
            iterations = restore_algorithm(alg, resume)
            for record in env.episodes:  # progress displays start where the saved run stood
                job.on_episode(record)
        elif writer is not None:
            writer.add_text("rsl_rl_config", json.dumps(cfg, indent=2))
        iterations = learn(alg, env, job.budget, writer, saver=saver, iterations=iterations)
    finally:
        if env is not None:
            env.close()
        if writer is not None:
            writer.close()
    wall = time.perf_counter() - start - measuring_s
    alg.eval_mode()
    actor = alg.actor

    def policy(obs: TensorDict) -> torch.Tensor:
        """The final policy's mean action (no exploration noise)."""
        return actor(obs.to(device), stochastic_output=False)

    return TrainResult(
        policy=policy,
        episodes=list(env.episodes),
        env_steps=env.total_steps,
        iterations=iterations,
        resumed_from=None if resume is None else {"iteration": int(resume["iteration"]),
                                                  "env_steps": int(resume["env"]["total_steps"])},
        extra={
            "kl_coef": alg.kl_coef,
            "action_std": reported_std if iterations and (reported_std := action_std(alg)) is not None
            else opts["init_noise_std"],
            "feature_shape": list(alg.actor.feature_shape),
            "obs_shape": list(env.obs_shape),
            "batch_size": job.num_envs * cfg["num_steps_per_env"],
            "num_mini_batches": cfg["algorithm"]["num_mini_batches"],
            "shared_encoder": alg.shared_encoder,
            "steps_per_s": env.total_steps / wall if wall > 0 else None,
            "pipeline": pipeline,
            "pipeline_rates": rates or None,
            "env_workers": env_workers,
            "rsl_rl_config": cfg,
        },
    )


def pipeline_setting(job: TrainJob, env: Any) -> dict[str, Any]:
    """What the faster pipeline depends on in a job: the env (the class and frame of ``env``, one of the
    job's), the encoder (class and size), the head and the number of envs (the machine is added by the
    measurement's cache key)."""
    frame = list(env.observation_space.shape)
    name = f"{type(env.unwrapped).__module__}.{type(env.unwrapped).__name__}"
    size = sum(p.numel() for p in job.encoder.parameters()) if isinstance(job.encoder, nn.Module) else None
    # the encoder by class and size, not by name: random and a pretrained entry of one architecture
    # cost the same, so one measurement serves both
    return {"env": name, "frame": frame, "encoder": type(job.encoder).__name__, "parameters": size,
            "head": job.head.name, "num_envs": job.num_envs}


def choose_pipeline(option: str | None) -> str:
    """The ``pipeline`` option, else ``$OFFENC_BENCH_PIPELINE``, else ``"auto"`` (validated)."""
    value = option or os.environ.get(PIPELINE_ENV_VAR) or RUNTIME_DEFAULTS["pipeline"]
    if option is None and value not in ("auto", *PIPELINES):
        raise ValueError(f"${PIPELINE_ENV_VAR} must be one of 'auto', 'sequential', 'overlapped', got {value!r}")
    return check_value("ppo", "pipeline", RUNTIME_OPTIONS["pipeline"], value)


def learn(alg: KLPenaltyPPO, env: EncodedVecEnv, budget: Budget, writer: Any = None,
          saver: ResumePoint | None = None, iterations: int = 0) -> int:
    """Whole PPO iterations until ``budget`` is reached (checked between iterations); returns how many the
    run has done (``iterations`` of them before this call, for a resumed run).

    Each iteration collects as many steps per env as the algorithm's rollout storage holds. With a
    ``saver``, the resumable state is saved between iterations when it is due, and on SIGTERM.
    """
    num_steps = alg.storage.num_transitions_per_env
    obs = env.get_observations()
    alg.train_mode()
    recent_rewards: deque[float] = deque((r.reward for r in env.episodes), maxlen=LOG_WINDOW)
    recent_lengths: deque[int] = deque((r.steps for r in env.episodes), maxlen=LOG_WINDOW)
    with (saver.on_sigterm() if saver is not None else contextlib.nullcontext()):
        while not budget.reached(len(env.episodes), env.total_steps):
            obs = _iteration(alg, env, obs, num_steps, writer, recent_rewards, recent_lengths)
            iterations += 1
            if saver is not None and saver.due():
                saver.save(alg, env, iterations)
    return iterations


def _iteration(alg: KLPenaltyPPO, env: EncodedVecEnv, obs: TensorDict, num_steps: int, writer: Any,
               recent_rewards: deque[float], recent_lengths: deque[int]) -> TensorDict:
    """One PPO iteration: a rollout of ``num_steps`` per env, GAE, the update, the logs; the next obs."""
    seen = len(env.episodes)
    start = time.perf_counter()
    with torch.inference_mode():  # rollout: no autograd graphs, storage holds plain tensors
        for _ in range(num_steps):
            actions = alg.act(obs)
            obs, rewards, dones, extras = env.step(actions)
            alg.process_env_step(obs, rewards, dones, extras)
        alg.compute_returns(obs)
    collect_time = time.perf_counter() - start
    start = time.perf_counter()
    with env.between_steps():  # the overlapped worker waits meanwhile: the update may use every thread
        stats = alg.update()
    learn_time = time.perf_counter() - start

    for record in env.episodes[seen:]:
        recent_rewards.append(record.reward)
        recent_lengths.append(record.steps)
    if writer is not None:
        step = env.total_steps  # x-axis in env steps, comparable across num_envs
        for key, value in stats.items():
            group = "Loss" if key in ("surrogate", "value", "entropy", "weight_penalty") else "Policy"
            writer.add_scalar(f"{group}/{key}", value, step)
        writer.add_scalar("Policy/action_std", alg.actor.output_std.mean().item(), step)
        if recent_rewards:
            writer.add_scalar("Train/mean_reward", sum(recent_rewards) / len(recent_rewards), step)
            writer.add_scalar(
                "Train/mean_episode_length", sum(recent_lengths) / len(recent_lengths), step
            )
        writer.add_scalar("Train/episodes", len(env.episodes), step)
        writer.add_scalar(
            "Perf/steps_per_s", env.num_envs * num_steps / (collect_time + learn_time), step
        )
        writer.add_scalar("Perf/collect_time_s", collect_time, step)
        writer.add_scalar("Perf/learn_time_s", learn_time, step)
    return obs


# -- resuming ------------------------------------------------------------------------------------------------


class ResumePoint:
    """Where and when :func:`train` saves the run's resumable state (``TrainJob.state_file``).

    The state holds the networks, the optimiser, ``kl_coef``, the iteration, the process's random
    generators and the envs (:meth:`EncodedVecEnv.resume_state`), saved between iterations (where the
    rollout storage is empty), every ``every_s`` seconds and when a SIGTERM arrives. ``key`` (the rsl-rl
    config, the seed, the number of envs) must match at load, so a state is never resumed into another run.
    """

    def __init__(self, path: Path, every_s: float, key: dict[str, Any]) -> None:
        self.path, self.every_s, self.key = path, every_s, key
        self._last = time.monotonic()
        self._stop: int | None = None  # the signal that asked this process to end, once one has

    @classmethod
    def for_job(cls, job: TrainJob, cfg: Mapping[str, Any], every_s: float | None) -> ResumePoint | None:
        """The job's resume point; None when the harness gives no ``state_file``."""
        if job.state_file is None:
            return None
        if every_s is None:
            raw = os.environ.get(SAVE_EVERY_ENV_VAR)
            try:
                every_s = float(raw) if raw else RUNTIME_DEFAULTS["save_every_s"]
            except ValueError:
                raise ValueError(f"${SAVE_EVERY_ENV_VAR} must be a number of seconds, got {raw!r}") from None
        key = {"config": json.loads(json.dumps(cfg)), "seed": job.seed, "num_envs": job.num_envs}
        return cls(Path(job.state_file), float(every_s), key)

    def load(self) -> dict[str, Any] | None:
        """The saved state, or None (no file, or one of another run or layout: then it is removed)."""
        if not self.path.is_file():
            return None
        try:
            state = load_state(self.path)
            if state.get("key") != self.key:
                raise ResumeMismatch("it was saved by a run with other settings")
        except ResumeMismatch as mismatch:
            warnings.warn(f"{self.path}: {mismatch}; the run starts again from the beginning", stacklevel=2)
            self.discard()
            return None
        return state

    def due(self) -> bool:
        """Whether to save after this iteration: the interval has passed, or a SIGTERM came."""
        return self._stop is not None or time.monotonic() - self._last >= self.every_s

    def save(self, alg: KLPenaltyPPO, env: EncodedVecEnv, iterations: int) -> None:
        """Save the state now (between iterations)."""
        save_state(self.path, {
            "key": self.key,
            "iteration": iterations,
            "actor": alg.actor.state_dict(),
            "critic": alg.critic.state_dict(),
            "optimizer": alg.optimizer.state_dict(),
            "kl_coef": float(alg.kl_coef),
            "action_std": action_std(alg),
            "rng": global_rng_state(),
            "env": env.resume_state(),
        })
        self._last = time.monotonic()
        if self._stop is not None:  # saved: now end as the signal would have ended the process
            signal.signal(self._stop, self._previous)
            os.kill(os.getpid(), self._stop)

    def discard(self) -> None:
        """Remove the saved state (it cannot be resumed)."""
        self.path.unlink(missing_ok=True)

    @contextlib.contextmanager
    def on_sigterm(self) -> Iterator[None]:
        """While training: a SIGTERM (a scheduler's preemption) makes the next :meth:`due` true, and the
        process ends after that save. Only the main thread can take signals; elsewhere nothing changes."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        self._previous = signal.getsignal(signal.SIGTERM)

        def request_stop(signum: int, frame: Any) -> None:
            self._stop = signum

        signal.signal(signal.SIGTERM, request_stop)
        try:
            yield
        finally:
            if self._stop is None:
                signal.signal(signal.SIGTERM, self._previous)


def restore_algorithm(alg: KLPenaltyPPO, state: Mapping[str, Any]) -> int:
    """Networks, optimiser, ``kl_coef`` and random generators as saved; the iteration the state was at."""
    alg.actor.load_state_dict(state["actor"])
    alg.critic.load_state_dict(state["critic"])
    alg.optimizer.load_state_dict(state["optimizer"])
    alg.kl_coef = float(state["kl_coef"])
    alg.restored_action_std = state.get("action_std")
    set_global_rng_state(state["rng"])  # last: building the networks drew from the generators
    return int(state["iteration"])


def action_std(alg: KLPenaltyPPO) -> float | None:
    """The mean action std of the actor's last stochastic forward (what the run reports as ``action_std``),
    or, before any forward since a resume, the one the resume state saved (None if neither exists)."""
    try:
        return float(alg.actor.output_std.mean().item())
    except AttributeError:  # no forward yet: a run resumed from the state saved after its last iteration
        return getattr(alg, "restored_action_std", None)


def _summary_writer(job: TrainJob) -> Any:
    from torch.utils.tensorboard import SummaryWriter  # imported lazily: tensorboard is slow to import

    job.log_dir.mkdir(parents=True, exist_ok=True)
    return SummaryWriter(log_dir=str(job.log_dir))


@hookimpl
def register_algorithms(register) -> None:
    register(
        AlgorithmSpec(
            name="ppo",
            train=train,
            defaults=DEFAULTS,
            description="rsl-rl PPO computing the paper's RLlib loss (KL penalty, value clip, L1/L2)",
            validate=resolve_options,
        )
    )
