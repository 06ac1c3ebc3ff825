"""rsl-rl models built from a :class:`HeadSpec`: the actor and the critic of every run.

rsl-rl constructs its models as ``Class(obs, obs_groups, obs_set, output_dim, **cfg)`` (the class is named by
``class_name = "module:Class"`` in its config). :class:`HeadModel` follows that signature and the interface
rsl-rl's PPO calls on a model (``forward``, ``get_output_log_prob``, ``output_distribution_params``, ...), so
it drops in where rsl-rl's ``MLPModel`` would, but its network is ``head.build(feature_shape, output_dim)``
and its input may be an N-D feature map rather than a flat vector::

    frozen encoder:    obs["policy"] (B, *feature_shape)                          -> head net -> (B, out)
    trainable encoder: obs["policy"] uint8 (B, 3, 4, H, W) -> /255 -> encoder -> reduce -> head net -> ...

The actor adds a Gaussian with a learnable, state-independent std (rsl-rl's ``GaussianDistribution``).
"""

from __future__ import annotations

import torch
from rsl_rl.modules.distribution import Distribution
from rsl_rl.utils import resolve_class
from tensordict import TensorDict
from torch import nn

from offenc_bench.contracts import HeadSpec


class HeadModel(nn.Module):
    """An actor or critic: ``[encoder -> head.reduce ->] head network [-> Gaussian]``.

    Args:
        obs: one batch of observations; its shape fixes the network's input shape.
        obs_groups: rsl-rl's mapping of observation sets to groups; ``obs_groups[obs_set]`` names one group.
        obs_set: ``"actor"`` or ``"critic"``.
        output_dim: number of actions (actor) or 1 (critic).
        head: the head spec; its ``build`` makes the network, its ``reduce`` runs after a trainable encoder.
        encoder: a trainable encoder (``e2e``) run on the uint8 clips; ``None`` when observations are
            already reduced features. Pass the same module to actor and critic to share it.
        distribution_cfg: rsl-rl distribution config (``{"class_name": ..., "init_std": ...}``) for a
            stochastic output (the actor); ``None`` for a deterministic one (the critic).
    """

    is_recurrent: bool = False

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        head: HeadSpec,
        encoder: nn.Module | None = None,
        distribution_cfg: dict | None = None,
    ) -> None:
        super().__init__()
        groups = obs_groups[obs_set]
        if len(groups) != 1:
            raise ValueError(f"HeadModel reads exactly one observation group, got {groups} for {obs_set!r}")
        self.obs_group = groups[0]
        self.head = head
        self.encoder = encoder
        self.feature_shape = self._probe_feature_shape(obs)

        self.distribution: Distribution | None = None
        net_output_dim = output_dim
        if distribution_cfg is not None:
            dist_class, dist_cfg = resolve_class(distribution_cfg)
            self.distribution = dist_class(output_dim, **dist_cfg)
            net_output_dim = self.distribution.input_dim
        self.net = head.build(self.feature_shape, net_output_dim)

    def encode(self, obs: TensorDict) -> torch.Tensor:
        """The head network's input ``(B, *feature_shape)``: the observation itself, or encoder + reduce."""
        x = obs[self.obs_group]
        if self.encoder is None:
            return x
        return self.head.reduce(self.encoder(x.float() / 255.0))

    def forward(
        self,
        obs: TensorDict,
        masks: torch.Tensor | None = None,
        hidden_state: None = None,
        stochastic_output: bool = False,
        features: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Network output; with ``stochastic_output`` (and a distribution) a sample from the Gaussian.

        ``features`` skips :meth:`encode` when the caller already computed it (a shared encoder runs once
        for actor and critic). ``masks`` and ``hidden_state`` exist for rsl-rl's recurrent interface only.
        """
        if features is None:
            features = self.encode(obs)
        out = self.net(features)
        if self.distribution is None:
            return out
        if stochastic_output:
            self.distribution.update(out)
            return self.distribution.sample()
        return self.distribution.deterministic_output(out)

    # -- the rest of the model interface rsl-rl's PPO uses -------------------------------------------------

    def reset(self, dones: torch.Tensor | None = None, hidden_state: None = None) -> None:
        """No recurrent state to reset."""

    def get_hidden_state(self) -> None:
        """No recurrent state: rsl-rl records ``None``."""

    def detach_hidden_state(self, dones: torch.Tensor | None = None) -> None:
        """No recurrent state."""

    def update_normalization(self, obs: TensorDict) -> None:
        """No observation normalisation: the features come from the encoder as they are."""

    @property
    def output_mean(self) -> torch.Tensor:
        return self._dist().mean

    @property
    def output_std(self) -> torch.Tensor:
        return self._dist().std

    @property
    def output_entropy(self) -> torch.Tensor:
        return self._dist().entropy

    @property
    def output_distribution_params(self) -> tuple[torch.Tensor, ...]:
        return self._dist().params

    def get_output_log_prob(self, outputs: torch.Tensor) -> torch.Tensor:
        """Log-probability of ``outputs`` under the distribution of the last stochastic forward."""
        return self._dist().log_prob(outputs)

    def get_kl_divergence(
        self, old_params: tuple[torch.Tensor, ...], new_params: tuple[torch.Tensor, ...]
    ) -> torch.Tensor:
        """KL(old || new) per sample."""
        return self._dist().kl_divergence(old_params, new_params)

    # -- internals -----------------------------------------------------------------------------------------

    def _dist(self) -> Distribution:
        if self.distribution is None:
            raise RuntimeError("this model has no output distribution (it is a critic)")
        return self.distribution

    @torch.no_grad()
    def _probe_feature_shape(self, obs: TensorDict) -> tuple[int, ...]:
        """One forward pass of the encoder (if any) on one observation; eval mode so norm stats stay put."""
        if self.encoder is None:
            return tuple(obs[self.obs_group].shape[1:])
        was_training = self.encoder.training
        self.encoder.eval()
        try:
            features = self.encode(obs[:1])
        finally:
            self.encoder.train(was_training)
        return tuple(features.shape[1:])
