"""The pluggy hook specifications: the whole public plugin API of offenc-bench.

A plugin is a module (or object) with functions decorated ``@offenc_bench.hookimpl`` whose names match
the hooks below. Each hook receives a ``register`` callable, so one module can add several named things
and the core owns the registry (the pattern of simonw/llm). A distribution makes its module known
through the ``offenc_bench`` entry-point group::

    [project.entry-points.offenc_bench]
    my_encoder = "my_package.my_encoder"

The built-in plugins in ``offenc_bench_plugins`` use exactly these hooks and entry points.
"""

from __future__ import annotations

from collections.abc import Callable

import pluggy

#: The pluggy project name and the entry-point group plugins are listed under.
PROJECT_NAME = "offenc_bench"

hookspec = pluggy.HookspecMarker(PROJECT_NAME)
hookimpl = pluggy.HookimplMarker(PROJECT_NAME)


@hookspec
def register_encoders(register: Callable) -> None:
    """Register video encoders: call ``register(EncoderSpec(name=..., build=...))`` once per encoder.

    ``build(**options)`` returns a ``torch.nn.Module`` taking clips float32 ``(B, 3, T, H, W)`` in [0, 1]
    and returning ``{"fmap": (B, C, T', H', W'), "proj": (B, D)}``.
    """


@hookspec
def register_heads(register: Callable) -> None:
    """Register head networks: call ``register(HeadSpec(name=..., reduce=..., build=...))`` once per head."""


@hookspec
def register_envs(register: Callable) -> None:
    """Register driving environments: call ``register(EnvSpec(name=..., make=...))`` once per env."""


@hookspec
def register_algorithms(register: Callable) -> None:
    """Register RL algorithms: call ``register(AlgorithmSpec(name=..., train=...))`` once per algorithm."""


#: hook name -> the plugin kind it registers.
HOOK_KINDS: dict[str, str] = {
    "register_encoders": "encoder",
    "register_heads": "head",
    "register_envs": "env",
    "register_algorithms": "algorithm",
}
