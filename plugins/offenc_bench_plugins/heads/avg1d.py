"""``avg1d_s`` / ``avg1d_xl``: FC actor/critic on ``fmap`` averaged over (T', H', W') -> (C,)."""

from __future__ import annotations

from functools import partial

import torch

from offenc_bench import HeadSpec, hookimpl
from offenc_bench.plugin_utils import FeatureTaps
from offenc_bench_plugins.heads.common import HEAD_SIZES, build_fc_head, tap


def reduce(taps: FeatureTaps) -> torch.Tensor:
    """``fmap`` (B, C, T', H', W') -> (B, C) by a global average; parameter-free."""
    return tap(taps, "fmap", 5).float().mean(dim=(2, 3, 4)).contiguous()


@hookimpl
def register_heads(register):
    for size, layers in HEAD_SIZES.items():
        register(
            HeadSpec(
                name=f"avg1d_{size}",
                reduce=reduce,
                build=partial(build_fc_head, size=size),
                description=f"fmap averaged over time and space -> FC {'/'.join(map(str, layers['fc']))}",
                tap="fmap",
            )
        )
