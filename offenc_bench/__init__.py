"""offenc-bench: which offline-trained video encoder, with which head, makes a PPO driving agent learn best.

The public plugin API::

    from offenc_bench import hookimpl, EncoderSpec, HeadSpec, EnvSpec, AlgorithmSpec
"""

from offenc_bench.contracts import (
    AlgorithmSpec,
    Budget,
    EncoderSpec,
    EnvSpec,
    EpisodeRecord,
    HeadSpec,
    RewardCoefficients,
    TrainJob,
    TrainResult,
)
from offenc_bench.hookspecs import hookimpl

__version__ = "0.1.0"

__all__ = [
    "AlgorithmSpec",
    "Budget",
    "EncoderSpec",
    "EnvSpec",
    "EpisodeRecord",
    "HeadSpec",
    "RewardCoefficients",
    "TrainJob",
    "TrainResult",
    "hookimpl",
    "__version__",
]
