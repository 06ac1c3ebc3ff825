"""The small data types that plugins and the core exchange.

Everything a plugin author needs to know about the shapes of data is written here:

* An **encoder** is a ``torch.nn.Module`` whose forward takes ``clips`` float32 ``(B, 3, T, H, W)``
  with values in [0, 1] (T = 4 frames, oldest first) and returns a mapping of feature taps: always
  ``fmap`` ``(B, C, T', H', W')`` (the last conv stage) and, when the encoder has a *learned* projection
  layer, ``proj`` ``(B, D)`` (that layer's output, e.g. MoCo's or BYOL's projector before BYOL's
  predictor). An encoder without one returns no ``proj``: a pooling of ``fmap`` is not a projection (it
  would make a ``proj`` head a copy of an ``fmap`` head), and :func:`offenc_bench.run.taps.check_taps`
  refuses it. Normalisation (mean/std) belongs inside the encoder so an exported file is self-contained.
* A **head** reads one tap (:attr:`HeadSpec.tap`), reduces it, parameter-free, once per env step
  (``reduce``), and builds the trainable actor and critic networks for the reduced shape (``build``). A
  suite that pairs a head with an encoder lacking its tap is refused before any work starts.
* An **environment** is a Gymnasium env whose observation is one RGB frame uint8 ``(H, W, 3)``, whose
  action is ``Box(-1, 1, (1,))`` steering, and whose per-step ``info`` carries ``lane_invasion``,
  ``collision``, ``route_id`` and ``route_completion``. The ``info`` of ``reset`` and of every step also
  carries ``driving_state``: the simulator's ground truth as a tuple of ``len(STATE_KEYS)`` finite floats,
  in the order and units of :data:`STATE_KEYS`, for the ``state`` control (a policy that sees the truth instead of
  pixels, which says what the training budget allows). It is never shown to an encoder.
* A **state encoder** (:attr:`EncoderSpec.observation` ``"state"``) reads that vector instead of clips:
  its forward takes ``state`` float32 ``(B, len(STATE_KEYS))`` and returns the single tap ``state``
  ``(B, D)``, which only heads with ``tap="state"`` (``fc_s``, ``fc_xl``) read.
* An **algorithm** trains a head (and, for trainable encoders, the encoder) from a :class:`TrainJob`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:  # keep `import offenc_bench` light: torch and gymnasium load only when used
    import gymnasium
    import torch

    from offenc_bench.data.recording import CorpusRecorder


#: The feature taps an encoder returns: ``{"fmap": (B,C,T',H',W')}`` plus ``"proj": (B,D)`` when it has a
#: learned projection (see the module docstring); a state encoder returns ``{"state": (B,D)}``.
FeatureTaps = Mapping[str, "torch.Tensor"]

#: The taps the contract knows, and the rank (batch axis included) of each. ``fmap`` is required of every
#: frame encoder; ``state`` is the one tap of a state encoder.
TAP_RANKS: dict[str, int] = {"fmap": 5, "proj": 2, "state": 2}

#: What an encoder reads: stacked RGB clips (every video encoder), or the env's ``driving_state`` vector
#: (the ``state`` control).
OBSERVATIONS: tuple[str, ...] = ("frames", "state")

#: The entries of ``info["driving_state"]``, in order, and their units: lateral offset from the centre of the
#: lane the ego is in (m, positive left), heading error (rad, body minus road, positive left), curvature of
#: the road over the next :data:`CURVATURE_LOOKAHEAD` m (1/m, positive left), bumper-to-bumper gap to the
#: nearest vehicle in the ego's path (m, :data:`STATE_GAP_CAP` when none is nearer), speed (m/s).
STATE_KEYS: tuple[str, ...] = ("lateral_offset", "heading_error", "curvature_ahead", "gap_ahead", "speed")

#: ``gap_ahead`` in ``driving_state`` is capped here (m), so "nobody ahead" is a finite number.
STATE_GAP_CAP = 60.0

#: ``curvature_ahead`` is the heading change of the road over this many metres ahead of the ego, divided by it.
CURVATURE_LOOKAHEAD = 20.0

#: Number of RGB frames stacked into one clip, oldest first (the paper's 4-frame input).
CLIP_FRAMES = 4

#: What a row does on a board. ``entry``: ranked. ``floor``: ranked too, and the 0 of the normalised AUC
#: (the untrained encoder). ``baseline``: ranked, and what P(improvement) compares each row against first
#: (the paper's end-to-end RL), the floor second. ``reference``: the control whose learning says whether the
#: budget suffices (the validity verdict) and sets the normalised AUC's 1. ``control``: any other control row
#: (shown, never ranked). A suite's ``roles:`` names the encoders; results record each run's role.
ROLES: tuple[str, ...] = ("entry", "floor", "baseline", "reference", "control")
#: The encoders a suite's ``roles:`` gives those roles when it says nothing (and the roles of results
#: written before runs recorded theirs).
DEFAULT_ROLES: dict[str, str] = {"floor": "random", "baseline": "e2e", "reference": "state"}


def role_of(encoder: str, control: bool, roles: dict[str, str] | None = None) -> str:
    """The role of a row of ``encoder`` (a control row or not) under ``roles`` (role -> encoder name;
    :data:`DEFAULT_ROLES` where None). The reference is a control, the floor and the baseline are not."""
    named = DEFAULT_ROLES if roles is None else roles
    if control:
        return "reference" if named.get("reference") == encoder else "control"
    for role in ("floor", "baseline"):
        if named.get(role) == encoder:
            return role
    return "entry"


#: How a pretraining scheme wants its samples drawn (see :class:`PretrainScheme`).
SAMPLINGS: tuple[str, ...] = ("clip", "pair", "sequence", "labelled")


class PretrainObjective(Protocol):
    """What a scheme's ``build_objective`` returns: a ``torch.nn.Module`` holding the encoder being trained
    plus whatever the scheme adds (projector, predictor, EMA target, queue, decoder, task heads).

    Batches are dicts of tensors; which keys exist depends on the scheme's ``sampling``:

    * ``"clip"``: ``clips`` float32 ``(B, 3, T, H, W)`` in [0, 1];
    * ``"pair"``: ``clips`` and ``positives`` ``(B, 3, T, H, W)``, two clips of the same video at different
      times, each augmented independently (temporal persistency), and ``video`` int64 ``(B,)``, the
      video's id in the corpus (so a contrastive loss never treats a clip of the same video as a negative);
    * ``"sequence"``: ``blocks`` ``(B, N, 3, T, H, W)``, N consecutive non-overlapping clips (DPC);
    * ``"labelled"``: ``clips`` plus labels of each clip's last frame: ``drivable`` and ``lanes`` uint8
      ``(B, H, W)`` masks, ``boxes`` float32 ``(B, K, 5)`` (class, cx, cy, w, h in [0, 1]; class -1 pads).
    """

    encoder: torch.nn.Module

    def __call__(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, Mapping[str, float]]:
        """The scalar loss to minimise and a few named numbers to log (e.g. accuracy, kl)."""
        ...

    def after_step(self, step: int) -> None:
        """Called after every optimizer step (EMA target updates, queue pushes); may do nothing."""
        ...

    # Optional: ``prepare(image_size, frames)``, called once before the optimizer is built, for layers whose
    # size depends on the clips (a read-out of the flattened fmap). Not part of the Protocol, so objectives
    # without it still satisfy it.


#: Pretraining loop options that change how a run is kept, never its weights (``snapshot_every``): left out of
#: a checkpoint's identity and of a run's encoder entry, so adding one keeps every id.
IDENTITY_FREE_LOOP_OPTIONS = ("snapshot_every",)


@dataclass(frozen=True)
class PretrainScheme:
    """An offline learning scheme; an :class:`EncoderSpec` that has one can be pretrained.

    The shared loop (:mod:`offenc_bench.pretrain.loop`) owns the optimizer, schedule, mixed precision,
    checkpoints, resume, loss curves and progress bar; the scheme only says how to draw samples and what
    the loss is.

    Attributes:
        sampling: one of :data:`SAMPLINGS`.
        build_objective: ``build_objective(encoder, options) -> PretrainObjective`` where ``encoder`` is
            the module the plugin's ``build`` made and ``options`` the scheme's resolved options.
        defaults: the scheme's own options (temperature, momentum, queue size, beta, ...).
        hflip: whether horizontal flips are a valid augmentation for this scheme (they swap the driving
            side, and mirror lane labels).
        augment: the scheme's own augmentation defaults (``AugmentConfig`` fields of
            :mod:`offenc_bench.data`, under a pretrain block's ``augment``), e.g. ``{"crop_scale": None}``
            for a scheme whose targets a crop would move; empty: the data module's SSL defaults.
        targets: ``"labelled"`` batches also carry each clip's ground truth (``targets=True`` of
            :func:`offenc_bench.data.make_loader`: ``lateral_offset``, ``heading_error``, ...).
    """

    sampling: str
    build_objective: Callable[[torch.nn.Module, Mapping[str, Any]], PretrainObjective]
    defaults: Mapping[str, Any] = field(default_factory=dict)
    hflip: bool = True
    augment: Mapping[str, Any] = field(default_factory=dict)
    targets: bool = False


@dataclass(frozen=True)
class EncoderSpec:
    """A video encoder that a suite can name.

    Attributes:
        name: the name suites use (``encoders: [random]``).
        build: ``build(**options) -> torch.nn.Module``; options come from the suite's ``options`` mapping
            (for example ``width``). The module follows the encoder contract in this module's docstring.
        description: one line shown by ``offenc-bench plugins``.
        trainable: ``True`` when the RL loss trains the encoder (the ``e2e`` baseline). The harness then
            stores uint8 frames in the rollout and hands the encoder to the algorithm; otherwise the
            encoder is frozen (eval mode, ``torch.inference_mode()``) and the rollout stores reduced features.
        pretrain: the offline scheme that trains this encoder (MoCo, BYOL, ...), or ``None``. A pretrained
            encoder's ``build`` accepts ``checkpoint=PATH`` and loads the weights the scheme produced.
        observation: what the encoder reads (one of :data:`OBSERVATIONS`): ``"frames"``, the 4-frame clips
            of the encoder contract; or ``"state"``, the env's ``driving_state`` vector ``(B, len(STATE_KEYS))``
            (the privileged ``state`` control). A state encoder has no probe and no ONNX export.
    """

    name: str
    build: Callable[..., torch.nn.Module]
    description: str = ""
    trainable: bool = False
    pretrain: PretrainScheme | None = None
    observation: str = "frames"

    def __post_init__(self) -> None:
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"encoder {self.name!r}: observation must be one of {OBSERVATIONS}, "
                             f"got {self.observation!r}")


@dataclass(frozen=True)
class HeadSpec:
    """A head network on top of the encoder's feature taps.

    Attributes:
        name: the name suites use (``heads: [avg2d_xl]``).
        reduce: parameter-free ``reduce(taps) -> Tensor (B, *feature_shape)``, applied once per env step
            so that rollout storage holds reduced features, never frames. It reads ``taps[tap]`` only.
        build: ``build(feature_shape, output_dim) -> torch.nn.Module`` mapping ``(B, *feature_shape)`` to
            ``(B, output_dim)``; called once for the actor (``output_dim`` = what its action distribution
            needs: with the ppo plugin's defaults 2 x the number of actions, mean and log-std as RLlib's
            DiagGaussian; the number of actions with ``free_log_std: true``) and once for the critic
            (``output_dim`` = 1). The network's last layer should be an ``nn.Linear`` (the algorithm may
            re-draw it at another init gain).
        description: one line shown by ``offenc-bench plugins``.
        tap: the feature tap ``reduce`` reads (a key of :data:`TAP_RANKS`): ``"fmap"`` or ``"proj"``, or
            ``"state"`` for the state control's heads. The harness refuses the head on an encoder without
            that tap, results record it, each run probes this tap, and the report sets the head's score
            against that probe.
    """

    name: str
    reduce: Callable[[FeatureTaps], torch.Tensor]
    build: Callable[[tuple[int, ...], int], torch.nn.Module]
    description: str = ""
    tap: str = "fmap"

    def __post_init__(self) -> None:
        if self.tap not in TAP_RANKS:
            raise ValueError(f"head {self.name!r}: tap must be one of {sorted(TAP_RANKS)}, got {self.tap!r}")


@dataclass(frozen=True)
class RewardCoefficients:
    """Reward per event: ``reward = lane_invasion * n_lane_invasions + collision * n_collisions``.

    The paper uses -2 per lane invasion and -30 per collision.
    """

    lane_invasion: float = -2.0
    collision: float = -30.0


@dataclass(frozen=True)
class EnvSpec:
    """A driving environment that a suite can name.

    ``make(routes=..., max_steps=..., reward=..., **options) -> gymnasium.Env`` where ``routes`` is a
    non-empty sequence of :class:`offenc_bench.suite.routes.Route` to spawn on, ``max_steps`` truncates an
    episode, ``reward`` is a :class:`RewardCoefficients`, and ``options`` come from the suite's
    ``env.options`` (for example ``image_size``). The env is seeded through ``reset(seed=...)``. Its
    ``metadata["render_fps"]`` is its steps per second (``1 / dt``): the harness stacks consecutive steps'
    frames, so that is the frame interval pretraining and probe clips are sampled at
    (:mod:`offenc_bench.data.frame_rate`). ``recorder``: a :class:`~offenc_bench.data.recording.CorpusRecorder`
    when the env can render a labelled pretraining corpus (``make-videos --env NAME``), else None.
    """

    name: str
    make: Callable[..., gymnasium.Env]
    description: str = ""
    recorder: CorpusRecorder | None = None


@dataclass(frozen=True)
class Budget:
    """How long one run trains: whole PPO iterations until either bound is reached."""

    episodes: int | None = None
    env_steps: int | None = None

    def reached(self, episodes: int, env_steps: int) -> bool:
        """True once ``episodes`` finished episodes or ``env_steps`` env steps are done."""
        if self.episodes is not None and episodes >= self.episodes:
            return True
        return self.env_steps is not None and env_steps >= self.env_steps


@dataclass(frozen=True)
class EpisodeRecord:
    """The metrics of one finished training episode (one row of ``curves.csv``)."""

    episode: int
    route_id: str
    reward: float
    steps: int
    lane_invasions: int
    collisions: int

    def as_dict(self) -> dict[str, Any]:
        return {
            "episode": self.episode,
            "route_id": self.route_id,
            "reward": self.reward,
            "steps": self.steps,
            "lane_invasions": self.lane_invasions,
            "collisions": self.collisions,
        }


@dataclass
class TrainJob:
    """Everything an algorithm needs for one run; built by the harness from a suite entry.

    Attributes:
        make_env: ``make_env(index) -> gymnasium.Env``; the algorithm creates ``num_envs`` of them.
        num_envs: number of parallel environments.
        encoder: the built encoder module (frozen unless ``encoder_spec.trainable``).
        encoder_spec: the spec it came from.
        head: the head spec (reduce + network factory).
        seed: the run's seed; the algorithm seeds torch, numpy and the envs from it.
        budget: when to stop.
        options: algorithm options (the algorithm's defaults overlaid with the suite's), plus
            ``env_workers`` (an int) when the suite's ``resources.env_workers`` asks for env subprocesses:
            a runtime setting, never part of a run id, which an algorithm hands to
            :class:`~offenc_bench.rl.vecenv.EncodedVecEnv` (its ``validate`` sees it too).
        log_dir: a directory the algorithm may write logs into (TensorBoard, checkpoints).
        on_episode: called once per finished episode, in order; drives progress bars (the result file's
            episodes are the ones :class:`TrainResult` returns).
        device: torch device string.
        state_file: where the algorithm may keep a resumable state of the run (None: nowhere). An
            algorithm that can resume saves it between iterations (atomically) and, when the file exists
            at the start, continues from it so that the run gives the episodes an uninterrupted run gives;
            one that cannot ignores it and the run starts again (see :mod:`offenc_bench.rl.resume`).
    """

    make_env: Callable[[int], gymnasium.Env]
    num_envs: int
    encoder: torch.nn.Module
    encoder_spec: EncoderSpec
    head: HeadSpec
    seed: int
    budget: Budget
    options: dict[str, Any]
    log_dir: Path
    on_episode: Callable[[EpisodeRecord], None] = lambda record: None
    device: str = "cpu"
    state_file: Path | None = None


@dataclass
class TrainResult:
    """What an algorithm returns: the episodes it finished, how much it did, and its final policy.

    ``policy(obs) -> actions`` maps the env adapter's observations (a TensorDict ``{"policy": (N, ...)}``,
    see :mod:`offenc_bench.rl.vecenv`) to deterministic actions ``(N, num_actions)``; the harness drives
    the evaluation episodes (the CARLA-style route records) with it. None: no evaluation.
    """

    episodes: list[EpisodeRecord]
    env_steps: int
    iterations: int
    extra: dict[str, Any] = field(default_factory=dict)
    policy: Callable[[Any], torch.Tensor] | None = None
    #: Where a resumed run continued (``{"iteration": i, "env_steps": n}``), None for one that ran whole;
    #: the harness records it in the result's provenance.
    resumed_from: dict[str, int] | None = None


@dataclass(frozen=True)
class AlgorithmSpec:
    """An RL algorithm that a suite can name.

    Attributes:
        name: the name suites use (``algorithm: {name: ppo}``).
        train: ``train(job: TrainJob) -> TrainResult``.
        defaults: the algorithm's default options; a suite's ``algorithm.options`` overlay them and the
            resolved mapping is written into every result.
        description: one line shown by ``offenc-bench plugins``.
        validate: optional ``validate(options)`` raising ``ValueError`` for a bad option value; the harness
            calls it on the resolved options before any run starts, so a typo fails in seconds.
    """

    name: str
    train: Callable[[TrainJob], TrainResult]
    defaults: Mapping[str, Any] = field(default_factory=dict)
    description: str = ""
    validate: Callable[[Mapping[str, Any]], Any] | None = None


#: The plugin kinds, as shown by ``offenc-bench plugins`` and used in error messages.
KINDS: tuple[str, ...] = ("encoder", "head", "env", "algorithm")

Spec = EncoderSpec | HeadSpec | EnvSpec | AlgorithmSpec

#: Which spec class each kind registers.
SPEC_TYPES: dict[str, type] = {
    "encoder": EncoderSpec,
    "head": HeadSpec,
    "env": EnvSpec,
    "algorithm": AlgorithmSpec,
}

