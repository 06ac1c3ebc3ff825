"""``pro1d_s`` / ``pro1d_xl``: FC actor/critic on the encoder's projection vector ``proj`` (D,)."""

from __future__ import annotations

from functools import partial

import torch

from offenc_bench import HeadSpec, hookimpl
from offenc_bench.plugin_utils import FeatureTaps
from offenc_bench_plugins.heads.common import HEAD_SIZES, build_fc_head, tap


def reduce(taps: FeatureTaps) -> torch.Tensor:
    """``proj`` (B, D) as contiguous float32; parameter-free."""
    return tap(taps, "proj", 2).float().contiguous()


@hookimpl
def register_heads(register):
    for size, layers in HEAD_SIZES.items():
        register(
            HeadSpec(
                name=f"pro1d_{size}",
                reduce=reduce,
                build=partial(build_fc_head, size=size),
                description=f"projection vector -> FC {'/'.join(map(str, layers['fc']))}",
                tap="proj",
            )
        )
