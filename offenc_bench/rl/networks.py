"""rsl-rl models built from a :class:`HeadSpec`: the actor and the critic of every run.

rsl-rl constructs its models as ``Class(obs, obs_groups, obs_set, output_dim, **cfg)`` (the class is named by
``class_name = "module:Class"`` in its config). :class:`HeadModel` follows that signature and the interface
rsl-rl's PPO calls on a model (``forward``, ``get_output_log_prob``, ``output_distribution_params``, ...), so
it drops in where rsl-rl's ``MLPModel`` would, but its network is ``head.build(feature_shape, output_dim)``
and its input may be an N-D feature map rather than a flat vector::

    frozen encoder:    obs["policy"] (B, *feature_shape)                          -> head net -> (B, out)
    trainable encoder: obs["policy"] uint8 (B, 3, 4, H, W) -> /255 -> encoder -> reduce -> head net -> ...

The actor adds a diagonal Gaussian. By default (the paper's RLlib ``DiagGaussian``, ``free_log_std:
false``) its network has two outputs per action, mean and log-std (:class:`StateDependentGaussian`); the
ppo option ``free_log_std: true`` gives the old single output plus a learnable, state-independent log-std
(rsl-rl's ``GaussianDistribution``). ``output_gain`` re-draws the network's output layer with another
gain: the built-in heads scale every output layer's init by 0.01 (they cannot tell actor from critic),
the paper's critic has gain 1 (the ppo option ``critic_output_gain``).
"""

from __future__ import annotations

import math

import torch
from rsl_rl.modules.distribution import Distribution, HeteroscedasticGaussianDistribution
from rsl_rl.utils import resolve_class
from tensordict import TensorDict
from torch import nn
from torch.distributions import Normal

from offenc_bench.contracts import HeadSpec


class StateDependentGaussian(HeteroscedasticGaussianDistribution):
    """RLlib's ``DiagGaussian``: the network's flat output ``(B, 2 A)`` is ``[mean | log_std]``.

    rsl-rl's ``HeteroscedasticGaussianDistribution`` wants a ``(B, 2, A)`` output from its own MLP (it
    re-initialises ``mlp[-2]``); heads return ``(B, out)`` and build their own layers, so this subclass
    splits the flat output the way RLlib does (``torch.chunk(inputs, 2, dim=1)`` in
    ``rllib/models/torch/torch_action_dist.py``) and sets the initial std through the output layer's
    log-std biases (:meth:`init_output_layer`). The log-std is clamped to ``std_range`` as rsl-rl does
    (the default range, ``[1e-6, 1e6]``, is never reached in practice).
    """

    def __init__(
        self, output_dim: int, init_std: float = 1.0, std_range: tuple[float, float] = (1e-6, 1e6)
    ) -> None:
        super().__init__(output_dim, init_std=init_std, std_range=std_range, std_type="log")

    @property
    def input_dim(self) -> int:
        """The network outputs mean and log-std for each action."""
        return 2 * self.output_dim

    def update(self, mlp_output: torch.Tensor) -> None:
        """The Gaussian of this network output: ``[mean | log_std]`` split along the last axis."""
        mean, log_std = mlp_output.chunk(2, dim=-1)
        std = log_std.clamp(self.log_std_range[0], self.log_std_range[1]).exp()
        self._distribution = Normal(mean, std)

    def deterministic_output(self, mlp_output: torch.Tensor) -> torch.Tensor:
        """The mean half of the output (the policy without exploration noise)."""
        return mlp_output[..., : self.output_dim]

    def as_deterministic_output_module(self) -> nn.Module:
        """Export-friendly :meth:`deterministic_output`."""
        return _MeanHalf(self.output_dim)

    def init_mlp_weights(self, mlp: nn.Module) -> None:
        """rsl-rl's hook assumes its own MLP layout; heads use :meth:`init_output_layer` instead."""

    @torch.no_grad()
    def init_output_layer(self, layer: nn.Linear) -> None:
        """Log-std biases = log(init_std), so the initial std is ``init_std`` (up to the small weights)."""
        if layer.bias is None:
            raise ValueError("a state-dependent log-std needs output-layer biases (they set init_noise_std)")
        layer.bias[self.output_dim :] = math.log(self.init_std)


class _MeanHalf(nn.Module):
    """Export-friendly deterministic output: the mean half of ``[mean | log_std]``."""

    def __init__(self, output_dim: int) -> None:
        super().__init__()
        self.output_dim = output_dim

    def forward(self, mlp_output: torch.Tensor) -> torch.Tensor:
        return mlp_output[..., : self.output_dim]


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
            stochastic output (the actor); ``None`` for a deterministic one (the critic). A distribution
            with an ``init_output_layer(layer)`` method (:class:`StateDependentGaussian`) gets the
            network's output layer after it is built.
        output_gain: re-draw the output layer (the network's final ``nn.Linear``) He-normal (fan_in,
            linear) times this gain, with zero biases; ``None`` keeps the head's own init.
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
        output_gain: float | None = None,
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
        if output_gain is not None:
            reinit_linear(output_layer(self.net, net_output_dim, head.name), output_gain)
        if hasattr(self.distribution, "init_output_layer"):
            self.distribution.init_output_layer(output_layer(self.net, net_output_dim, head.name))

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

    def head_weights(self) -> list[nn.Parameter]:
        """The head network's weight matrices and kernels (2+ dims): what the L1/L2 penalties act on.

        Biases, a state-independent log-std (it lives in the distribution) and the encoder are left out.
        """
        return [p for p in self.net.parameters() if p.dim() >= 2]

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


def output_layer(net: nn.Module, output_dim: int, head_name: str) -> nn.Linear:
    """The network's output layer: its last leaf module (in registration order, ``nn.Identity`` skipped).

    It must be an ``nn.Linear`` with ``output_dim`` outputs: a squashing activation after it would make a
    re-drawn gain or a log-std bias mean something else.
    """
    leaves = [m for m in net.modules() if not list(m.children()) and not isinstance(m, nn.Identity)]
    last = leaves[-1] if leaves else None
    if not isinstance(last, nn.Linear) or last.out_features != output_dim:
        raise ValueError(
            f"head {head_name!r}: its network must end in an nn.Linear with {output_dim} outputs to set the "
            f"output gain or a state-dependent log-std (ppo options critic_output_gain: null and "
            f"free_log_std: true keep the head's own output layer)"
        )
    return last


@torch.no_grad()
def reinit_linear(layer: nn.Linear, gain: float) -> None:
    """He-normal (fan_in, linear) weights times ``gain``, zero bias: the heads' output-layer init."""
    nn.init.kaiming_normal_(layer.weight, nonlinearity="linear")
    layer.weight.mul_(gain)
    if layer.bias is not None:
        nn.init.zeros_(layer.bias)
