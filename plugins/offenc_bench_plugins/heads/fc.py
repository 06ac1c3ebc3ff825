"""``fc_s`` / ``fc_xl``: the heads of the ``state`` control, the FC layers of the ``_s``/``_xl`` heads on the
``state`` tap (the scaled ground-truth vector), so the control's actor and critic have the pixel heads' size."""

from __future__ import annotations

from functools import partial

import torch

from offenc_bench import HeadSpec, hookimpl
from offenc_bench.plugin_utils import FeatureTaps
from offenc_bench_plugins.heads.common import HEAD_SIZES, build_fc_head, tap


def reduce(taps: FeatureTaps) -> torch.Tensor:
    """``state`` (B, D) as it is; parameter-free."""
    return tap(taps, "state", 2).float()


@hookimpl
def register_heads(register):
    for size, layers in HEAD_SIZES.items():
        register(
            HeadSpec(
                name=f"fc_{size}",
                reduce=reduce,
                build=partial(build_fc_head, size=size),
                description=f"state control's head: driving_state -> FC {'/'.join(map(str, layers['fc']))}",
                tap="state",
            )
        )
