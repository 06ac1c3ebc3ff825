"""The public helpers a plugin may import, beside the specs and ``hookimpl`` of :mod:`offenc_bench`.

Everything here is API: documented, in ``__all__``, and what our own plugins import (a test refuses a
built-in plugin that reaches into any other core module). Anything not listed may change without notice.

Contracts (shapes and names every plugin agrees on):
    ``FeatureTaps`` (an encoder's output), ``TAP_RANKS`` (the taps and their ranks), ``CLIP_FRAMES`` (4
    frames per clip), ``PretrainScheme`` (an encoder's offline-training scheme), ``STATE_KEYS``,
    ``STATE_GAP_CAP`` and ``CURVATURE_LOOKAHEAD`` (the env's ``info["driving_state"]``).
Checkpoints and pretraining:
    ``load_pretrained`` (build an encoder from a checkpoint of the shared pretraining loop, options
    defaulting to the checkpoint's), ``CheckpointError``, ``ema_copy`` / ``ema_update`` (momentum encoders).
ONNX:
    ``export_encoder``, ``load_onnx_encoder``, ``OnnxRuntimeEncoder`` (the frozen-encoder contract).
RL:
    ``EncodedVecEnv`` (the rsl-rl VecEnv adapter: frame stack, batched frozen encoder, head reduce,
    episode records), ``OBS_GROUP``, ``PIPELINES``, ``overlap_obstacles``, ``env_seed``, ``seed_everything``;
    ``choose_by_measurement`` (``pipeline: auto``: the faster strategy on this machine, measured once);
    resuming a run (:mod:`offenc_bench.rl.resume`): ``save_state`` / ``load_state``, ``global_rng_state`` /
    ``set_global_rng_state``, ``ResumeMismatch`` (``EncodedVecEnv.resume_state`` and ``resume=``);
    the actor-critic networks an rsl-rl algorithm builds on a head: ``HeadModel`` (a head's network as
    rsl-rl's model, an ``e2e`` encoder inside it) and ``StateDependentGaussian`` (RLlib's
    DiagGaussian: the log-std as a second network output). rsl-rl takes classes or ``module:Class``
    names; the ppo plugin hands it these classes (its options record them under the names
    ``offenc_bench.rl.networks:HeadModel`` and ``...:StateDependentGaussian``, kept as they were
    because options are part of every run id).
Route envs:
    ``RouteDrivingEnv`` (:mod:`offenc_bench.route_env.base`: the base the built-in ``highway`` and ``bullet``
    envs share; the rest of the kit is in :mod:`offenc_bench.route_env`, imported on first use because it
    loads highway-env).
Routes:
    ``Route``, ``RouteFileError``, ``load_routes``, ``packaged_route_file``, ``select_routes``,
    ``from_carla_frame`` (CARLA leaderboard route files).
Options (:mod:`offenc_bench.options`, one validator and one error wording for every plugin):
    ``Option``, ``int_option``, ``number_option``, ``flag_option``, ``choice_option``, ``text_option``,
    ``validate_options``, ``check_value``, ``unknown_option``.
Corpus recorders (an env's ``EnvSpec.recorder``, what ``make-videos`` renders):
    ``CorpusRecorder``, ``VideoPlan``, ``InDomain``, ``FrameRecord``, ``Recorder``, ``PROBE_LABELS``, ``GAP_CAP``.
"""

from typing import TYPE_CHECKING

from offenc_bench.contracts import (
    CLIP_FRAMES,
    CURVATURE_LOOKAHEAD,
    STATE_GAP_CAP,
    STATE_KEYS,
    TAP_RANKS,
    FeatureTaps,
    PretrainScheme,
)
from offenc_bench.data.recording import (
    GAP_CAP,
    PROBE_LABELS,
    CorpusRecorder,
    FrameRecord,
    InDomain,
    Recorder,
    VideoPlan,
)
from offenc_bench.options import (
    Option,
    check_value,
    choice_option,
    flag_option,
    int_option,
    number_option,
    text_option,
    unknown_option,
    validate_options,
)
from offenc_bench.pretrain.checkpoints import CheckpointError, load_pretrained
from offenc_bench.pretrain.ema import ema_copy, ema_update
from offenc_bench.pretrain.onnx_io import OnnxRuntimeEncoder, export_encoder, load_onnx_encoder
from offenc_bench.rl.networks import HeadModel, StateDependentGaussian
from offenc_bench.rl.pipeline_choice import choose_by_measurement
from offenc_bench.rl.resume import (
    ResumeMismatch,
    global_rng_state,
    load_state,
    save_state,
    set_global_rng_state,
)
from offenc_bench.rl.seeding import env_seed, seed_everything
from offenc_bench.rl.stepping import PIPELINES, overlap_obstacles
from offenc_bench.rl.vecenv import OBS_GROUP, EncodedVecEnv
from offenc_bench.suite.routes import (
    Route,
    RouteFileError,
    from_carla_frame,
    load_routes,
    packaged_route_file,
    select_routes,
)

if TYPE_CHECKING:  # at run time through __getattr__ below
    from offenc_bench.route_env.base import RouteDrivingEnv

__all__ = [
    "RouteDrivingEnv",
    "CLIP_FRAMES",
    "CURVATURE_LOOKAHEAD",
    "GAP_CAP",
    "OBS_GROUP",
    "PIPELINES",
    "PROBE_LABELS",
    "STATE_GAP_CAP",
    "STATE_KEYS",
    "TAP_RANKS",
    "CheckpointError",
    "CorpusRecorder",
    "EncodedVecEnv",
    "FeatureTaps",
    "FrameRecord",
    "HeadModel",
    "InDomain",
    "OnnxRuntimeEncoder",
    "Option",
    "PretrainScheme",
    "Recorder",
    "ResumeMismatch",
    "Route",
    "RouteFileError",
    "StateDependentGaussian",
    "VideoPlan",
    "check_value",
    "choice_option",
    "choose_by_measurement",
    "flag_option",
    "int_option",
    "number_option",
    "text_option",
    "unknown_option",
    "validate_options",
    "ema_copy",
    "ema_update",
    "env_seed",
    "export_encoder",
    "from_carla_frame",
    "global_rng_state",
    "load_onnx_encoder",
    "load_pretrained",
    "load_routes",
    "load_state",
    "overlap_obstacles",
    "packaged_route_file",
    "save_state",
    "seed_everything",
    "select_routes",
    "set_global_rng_state",
]


def __getattr__(name: str) -> object:
    """``RouteDrivingEnv`` on first use: the route-env kit imports highway-env, which most plugins never need."""
    if name == "RouteDrivingEnv":
        from offenc_bench.route_env.base import RouteDrivingEnv

        return RouteDrivingEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
