"""``avg2d_s`` / ``avg2d_xl``: ``fmap`` averaged over T' -> (C, H', W') -> 2 convs (k 2, s 1) -> FC.

The convs remove one row and column each, so H' and W' must be at least 3; the paper's 4x4 map becomes
2x2 x 512 = 2048 values before FC 400/100. A smaller map raises ``ValueError`` when the head is built.
"""

from __future__ import annotations

from functools import partial

import torch

from offenc_bench import HeadSpec, hookimpl
from offenc_bench.plugin_utils import FeatureTaps
from offenc_bench_plugins.heads.common import HEAD_SIZES, build_conv_head, tap


def reduce(taps: FeatureTaps) -> torch.Tensor:
    """``fmap`` (B, C, T', H', W') -> (B, C, H', W') by averaging time; parameter-free."""
    return tap(taps, "fmap", 5).float().mean(dim=2).contiguous()


@hookimpl
def register_heads(register):
    for size, layers in HEAD_SIZES.items():
        conv, fc = "/".join(map(str, layers["conv"])), "/".join(map(str, layers["fc"]))
        register(
            HeadSpec(
                name=f"avg2d_{size}",
                reduce=reduce,
                build=partial(build_conv_head, size=size),
                description=f"fmap averaged over time -> conv {conv} (k2 s1) -> FC {fc}",
                tap="fmap",
            )
        )
