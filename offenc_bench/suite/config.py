"""Suites: the YAML that says what to score, validated with precise errors and expanded into runs.

A suite mimics a CARLA leaderboard: routes, an env, episode rules and reward, and the matrix of
encoders x heads x seeds trained by one algorithm under one budget::

    suite: quick
    description: CPU smoke test of the study
    routes: {file: routes_training.xml, ids: ["31", "35", "46"]}
    env: {name: highway, options: {image_size: 64}}
    episode: {max_steps: 400, reward: {lane_invasion: -2.0, collision: -30.0}}
    encoders:
      - random
      - {name: e2e, options: {width: 16}}
      - {name: moco, options: {width: 16}, checkpoint: checkpoints/moco.pt}
      - {name: byol, options: {width: 16}, pretrain: {data: videos/, steps: 2000, lr: 1.0e-3}}
    heads: [avg1d_s, pro1d_s]
    exclude: [{encoder: dpc, head: "pro1d_*"}]   # cells not to run (dpc has no proj tap)
    controls: [{encoder: state, head: fc_s}]    # control rows: run for every seed, marked, never ranked
    algorithm: {name: ppo, options: {learning_rate: 3.0e-4}}
    # algorithm: {..., head_options: [{heads: "pro1d_*", options: {learning_rate: 1.0e-4}}]}  # some heads
    seeds: [0, 1, 2]
    num_envs: 10
    budget: {episodes: 200}

An encoder entry may name a ``checkpoint`` written by ``offenc-bench pretrain`` (a path relative to the
suite file), or give a ``pretrain`` block: ``data`` (a video folder, relative to the suite file) plus any
loop option (``offenc_bench.pretrain.config.LOOP_FIELDS``: steps, batch_size, lr, ...) and scheme option
(temperature, queue_size, beta, ...). ``image_size`` defaults to the env's ``image_size``, so the encoder is
pretrained at the resolution it will see. ``offenc-bench run`` pretrains a missing checkpoint first, into
``OUT/checkpoints/<scheme>-<hash>.pt`` where the hash covers the data's fingerprint and the resolved
configuration, so a rerun (or another suite with the same block) reuses it.

Every error raised here is a :class:`SuiteError` whose message names the file, the line, the field and
what is allowed.
"""

from __future__ import annotations

import copy
import fnmatch
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from dataclasses import field as dataclass_field
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    field_validator,
    model_validator,
)

from offenc_bench.contracts import IDENTITY_FREE_LOOP_OPTIONS, Budget, RewardCoefficients
from offenc_bench.plugins import PluginError, PluginRegistry, is_class_path, unknown_name_message
from offenc_bench.suite.routes import Route, RouteFileError, load_routes, resolve_route_file


class SuiteError(ValueError):
    """A suite that cannot run; the message says where (file:line, field) and how to fix it."""


class _SuiteLoader(yaml.SafeLoader):
    """PyYAML's safe loader, reading ``3e-4`` as a float as YAML 1.2 does (PyYAML's 1.1 needs ``3.0e-4``),
    and refusing a key written twice in one mapping (PyYAML keeps the last silently; YAML forbids it)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, Any] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            try:
                first = seen.setdefault(key, key_node)
            except TypeError:  # an unhashable key: let PyYAML's own error say so
                continue
            if first is not key_node:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} appears twice in one mapping (first on line "
                    f"{first.start_mark.line + 1}); keep one", key_node.start_mark)
        return super().construct_mapping(node, deep=deep)


_SuiteLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _yaml(text: str) -> Any:
    return yaml.load(text, Loader=_SuiteLoader)  # noqa: S506 - a SafeLoader subclass


# --------------------------------------------------------------------------------------------- schema
class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RoutesConfig(_Strict):
    file: str = Field(description="CARLA route XML: a path (relative to the suite) or a packaged file name")
    ids: list[str] = Field(min_length=1, description="route ids to spawn on")

    @field_validator("ids", mode="before")
    @classmethod
    def _ids_as_strings(cls, value: Any) -> Any:
        # Route ids are strings in the XML; `ids: [31, 35]` is the natural thing to write.
        if isinstance(value, list):
            return [str(v) if isinstance(v, int) and not isinstance(v, bool) else v for v in value]
        return value


class EnvConfig(_Strict):
    name: str
    options: dict[str, Any] = Field(default_factory=dict)


class RewardConfig(_Strict):
    lane_invasion: float = -2.0
    collision: float = -30.0


class EpisodeConfig(_Strict):
    max_steps: int = Field(400, gt=0)
    reward: RewardConfig = Field(default_factory=RewardConfig)


class PluginRef(_Strict):
    """An encoder or head entry: a bare name or ``{name, options}``."""

    name: str
    options: dict[str, Any] = Field(default_factory=dict)


class PretrainBlock(BaseModel):
    """An encoder's ``pretrain:`` block: ``data`` plus loop and scheme options (checked against the
    installed scheme when the suite is loaded with a registry)."""

    model_config = ConfigDict(extra="allow", frozen=True)

    data: str = Field(description="video folder to pretrain on (relative to the suite file)")


class EncoderRef(PluginRef):
    """An encoder entry: ``{name, options}`` plus, for a pretrained scheme, ``checkpoint`` or ``pretrain``."""

    checkpoint: str | None = Field(None, description="encoder checkpoint file (relative to the suite file)")
    pretrain: PretrainBlock | None = None
    backend: Literal["torch", "onnxruntime"] = Field(
        "torch", description="frozen inference: torch, or the encoder exported to ONNX and run by onnxruntime")

    @model_validator(mode="after")
    def _one_source_of_weights(self) -> EncoderRef:
        if self.checkpoint is not None and self.pretrain is not None:
            raise ValueError("give `checkpoint` (a file to load) or `pretrain` (a block to train one), not both")
        return self

    def identity(self) -> dict[str, Any]:
        """The entry as plain data, without unset fields (so entries without weights keep their run ids)."""
        data: dict[str, Any] = {"name": self.name, "options": self.options}
        if self.checkpoint is not None:
            data["checkpoint"] = self.checkpoint
        if self.pretrain is not None:  # less what keeps no weight apart (snapshots), so adding it keeps ids
            data["pretrain"] = {k: v for k, v in self.pretrain.model_dump().items()
                                if k not in IDENTITY_FREE_LOOP_OPTIONS}
        if self.backend != "torch":
            data["backend"] = self.backend
        return data


class HeadOptions(_Strict):
    """Algorithm options for some heads only: ``{heads: "*_xl", options: {learning_rate: 3.0e-4}}``.

    For settings that depend on the head's size, tuned on the suite's controls (never on the entries it
    ranks) and written beside the reason. ``heads`` is a shell-style pattern on head names (matrix heads
    and control heads alike); the rule's options override the suite's values of those keys for every run
    of a matching head. A run records them apart (``head_algorithm_options`` in its config, part of its
    head's entry), so the runs of other heads keep their ids and ``report`` keeps all of them one suite.
    """

    heads: str = Field(description="head name or pattern, e.g. fc_xl or '*_xl'")
    options: dict[str, Any] = Field(min_length=1, description="algorithm options for those heads")

    def matches(self, head: str) -> bool:
        return fnmatch.fnmatchcase(head, self.heads)


class AlgorithmConfig(_Strict):
    name: str = "ppo"
    options: dict[str, Any] = Field(default_factory=dict)
    head_options: list[HeadOptions] = Field(
        default_factory=list, description="options for matching heads only, applied in order over `options`")


class BudgetConfig(_Strict):
    episodes: int | None = Field(None, gt=0)
    env_steps: int | None = Field(None, gt=0)

    @model_validator(mode="after")
    def _one_bound(self) -> BudgetConfig:
        if self.episodes is None and self.env_steps is None:
            raise ValueError("give `episodes` or `env_steps` (or both; training stops at the first reached)")
        return self


class ProbeConfig(_Strict):
    """Linear probe of each run's encoder on a labelled corpus (``offenc-bench make-videos``)."""

    data: str = Field(description="make-videos corpus folder (relative to the suite file)")
    clips: int = Field(256, ge=16, le=100_000, description="training clips; a quarter as many held out")
    supervised_steps: int = Field(600, ge=0, le=100_000, description="training steps (32 clips each) of the "
                                  "supervised reference row (offenc_bench.run.probe.references); 0: no "
                                  "supervised row, the raw-pixel reference alone")
    targets: list[str] | None = Field(None, min_length=1, description="the targets the probe's summary counts "
                                      "(mean R^2, ridge, warnings); default all of offenc_bench.data.recording.PROBE_TARGETS")
    in_domain: str | None = Field(None, description="an in-domain corpus folder (a corpus block with in_domain: "
                                  "true): the same probe on clips of the suite's own env, split by episode; the "
                                  "result's probe is then this one (what the leaderboard reads) and the probe of "
                                  "`data` (the transfer probe) sits under its `transfer` key")

    @field_validator("targets")
    @classmethod
    def _known_targets(cls, value: list[str] | None) -> list[str] | None:
        from offenc_bench.data.recording import PROBE_TARGETS

        if value is not None:
            unknown = [t for t in value if t not in PROBE_TARGETS]
            if unknown or len(set(value)) != len(value):
                raise ValueError(f"targets must be distinct names of {', '.join(PROBE_TARGETS)}, got {value}")
        return value


class EvaluationConfig(_Strict):
    """Evaluation episodes with the final policy, scored as CARLA leaderboard route records."""

    episodes_per_route: int = Field(1, ge=1, le=100, description="repetitions of each route")
    max_steps: int | None = Field(None, gt=0, description="step limit; null: drive until the route ends")
    start: Literal["route_start", "random"] = Field("route_start", description="where each episode spawns")


class ResourcesConfig(_Strict):
    """What one run (and one pretraining) asks of a machine: CPU cores and a share of a GPU.

    The Ray executor schedules each task with these (``--cpus-per-run``/``--gpus-per-run`` override them);
    on the CPU a run's torch threads are set to ``cpus`` (at least 1), so parallel runs do not
    oversubscribe the cores. Not part of any run id: where a run ran does not change what it computes.
    """

    cpus: float = Field(1.0, gt=0, le=1024, description="CPU cores per run")
    gpus: float = Field(0.0, ge=0, le=64, description="GPUs per run; fractions share one GPU (e.g. 0.25)")
    pretrain_cpus: float | None = Field(None, gt=0, le=1024, description="CPU cores per pretraining "
                                        "(default: cpus); its data loader decodes video on them")
    pretrain_gpus: float | None = Field(None, ge=0, le=64, description="GPUs per pretraining (default: gpus)")
    env_workers: int = Field(0, ge=0, le=256, description="subprocesses that step a run's envs (0: in the "
                             "run's process); same results, more cores")

    def for_pretraining(self) -> ResourcesConfig:
        """What a pretraining task asks for: ``pretrain_cpus``/``pretrain_gpus``, else a run's."""
        return ResourcesConfig(cpus=self.pretrain_cpus or self.cpus,
                               gpus=self.gpus if self.pretrain_gpus is None else self.pretrain_gpus)


class ComputeBudget(_Strict):
    """The compute a suite is meant to fit: ``plan`` predicts its wall time on these resources and says
    whether it fits within ``hours`` (CLI ``--gpus``/``--cpus``/``--nodes`` override the machine)."""

    hours: float = Field(gt=0, description="wall-clock hours the whole suite should take")
    gpus: int = Field(0, ge=0, le=1024, description="GPUs per node")
    cpus: int = Field(1, ge=1, le=100_000, description="CPU cores per node")
    nodes: int = Field(1, ge=1, le=10_000)


class CorpusConfig(_Strict):
    """A video corpus ``offenc-bench run`` renders with ``make-videos`` before pretraining needs it.

    ``dir`` (relative to the suite file) is what ``pretrain.data`` and ``probe.data`` then name. A folder
    that already holds a corpus rendered with these settings is reused; other settings are an error.
    """

    dir: str = Field(description="corpus folder to render into (relative to the suite file)")
    hours: float = Field(gt=0, le=1000, description="hours of footage (0.02 = 72 s)")
    image_size: int = Field(128, ge=16, le=512, multiple_of=2, description="frame size in px (even)")
    fps: int = Field(10, ge=2, le=50)
    video_seconds: float = Field(60.0, ge=5, le=3600, description="length of each video (s)")
    seed: int = Field(0, ge=0)
    env: str = Field("highway", description="simulator that renders (see `offenc-bench make-videos --help`)")
    looks: int | None = Field(None, ge=1, le=100_000, description="a transfer corpus' pool of looks (appearance "
                              "and camera mount), each shared by many videos so that videos of one look are each "
                              "other's negatives; null: every video a look of its own")
    in_domain: bool = Field(False, description="record in the suite's own RL env (its env options, look and "
                            "routes; env defaults to the suite's): the clips the in-domain probe and the "
                            "oracle control read. false: every video in a look of its own (transfer)")


class ExcludeRule(_Strict):
    """A cell of the encoder x head matrix not to run: ``{encoder: dpc, head: "pro1d_*"}`` (shell-style
    patterns on plugin names), for pairs that cannot be made, such as a ``proj`` head on an encoder
    without a learned projection."""

    encoder: str = Field(description="encoder name or pattern")
    head: str = Field(description="head name or pattern")

    def matches(self, encoder: str, head: str) -> bool:
        return fnmatch.fnmatchcase(encoder, self.encoder) and fnmatch.fnmatchcase(head, self.head)


class ControlRef(_Strict):
    """A control row, run for every seed beside the matrix and marked as a control in every table (never
    ranked): ``{encoder: state, head: fc_s}``, the privileged ``state`` control that says what the budget
    allows when perception is solved."""

    encoder: EncoderRef
    head: PluginRef

    @field_validator("encoder", "head", mode="before")
    @classmethod
    def _name_to_ref(cls, value: Any) -> Any:
        return {"name": value} if isinstance(value, str) else value

    @model_validator(mode="after")
    def _no_weights(self) -> ControlRef:
        if self.encoder.checkpoint is not None:
            raise ValueError("a control's encoder loads no checkpoint file; a pretrained encoder is an entry: "
                             "list it under encoders (a control may pretrain, as the oracle trains on the "
                             "targets, through its own pretrain block)")
        return self


#: Tags of the ``corpus`` union (one block or a list): pydantic puts them in error locations, which the
#: suite's error messages leave out (``corpus.image_size``, ``corpus[1].fps``).
_ONE_CORPUS, _CORPUS_LIST = "<one corpus block>", "<corpus list>"
_ONE_BUDGET, _BUDGET_LIST = "<one compute budget>", "<compute budget list>"
UNION_TAGS = frozenset({_ONE_CORPUS, _CORPUS_LIST, _ONE_BUDGET, _BUDGET_LIST})


class SuiteConfig(_Strict):
    suite: str = Field(pattern=r"^[A-Za-z0-9_.-]+$", description="suite name (used in directory names)")
    description: str = ""
    routes: RoutesConfig
    env: EnvConfig
    episode: EpisodeConfig = Field(default_factory=EpisodeConfig)
    encoders: list[EncoderRef] = Field(min_length=1)
    heads: list[PluginRef] = Field(min_length=1)
    exclude: list[ExcludeRule] = Field(default_factory=list, description="encoder x head pairs not to run")
    controls: list[ControlRef] = Field(default_factory=list, description="control rows (never ranked)")
    algorithm: AlgorithmConfig = Field(default_factory=AlgorithmConfig)
    seeds: list[int] = Field(min_length=1)
    num_envs: int = Field(10, gt=0, le=256)
    budget: BudgetConfig
    probe: ProbeConfig | None = None
    corpus: Annotated[
        Annotated[CorpusConfig, Tag(_ONE_CORPUS)] | Annotated[list[CorpusConfig], Tag(_CORPUS_LIST)],
        Discriminator(lambda value: _CORPUS_LIST if isinstance(value, list) else _ONE_CORPUS),
    ] | None = Field(None, description="the corpus (or a list of corpora) `run` renders first")
    evaluation: EvaluationConfig = Field(default_factory=EvaluationConfig)
    resources: ResourcesConfig | None = Field(None, description="per-run CPUs and GPUs (the Ray executor, "
                                              "torch threads); not part of run ids")
    compute_budget: Annotated[
        Annotated[ComputeBudget, Tag(_ONE_BUDGET)] | Annotated[list[ComputeBudget], Tag(_BUDGET_LIST)],
        Discriminator(lambda value: _BUDGET_LIST if isinstance(value, list) else _ONE_BUDGET),
    ] | None = Field(None, description="what the suite should fit (offenc-bench plan): one machine, or a list "
                                       "of machines it should fit each of")

    @field_validator("encoders", "heads", mode="before")
    @classmethod
    def _names_to_refs(cls, value: Any) -> Any:
        if isinstance(value, list):
            return [{"name": v} if isinstance(v, str) else v for v in value]
        return value

    @field_validator("seeds")
    @classmethod
    def _distinct_seeds(cls, value: list[int]) -> list[int]:
        if len(set(value)) != len(value):
            raise ValueError(f"seeds must be distinct, got {value}")
        return value

    @model_validator(mode="before")
    @classmethod
    def _in_domain_env(cls, data: Any) -> Any:
        """An in-domain corpus block without ``env`` is recorded by the suite's env."""
        if not isinstance(data, dict) or not isinstance(data.get("env"), dict):
            return data
        blocks = data.get("corpus")
        listed = blocks if isinstance(blocks, list) else [blocks]
        filled = [{**b, "env": data["env"].get("name")}
                  if isinstance(b, dict) and b.get("in_domain") is True and "env" not in b else b for b in listed]
        if filled == listed:
            return data
        return {**data, "corpus": filled if isinstance(blocks, list) else filled[0]}

    @model_validator(mode="after")
    def _in_domain_corpora(self) -> SuiteConfig:
        dirs = [block.dir for block in self.corpora]
        if len(set(dirs)) != len(dirs):
            raise ValueError(f"corpus: two blocks render into one folder ({dirs}); give each its own dir")
        for block in self.corpora:
            if block.in_domain and block.looks is not None:
                raise ValueError(f"corpus {block.dir!r}: an in_domain corpus has the RL env's own look; looks is for "
                                 "transfer corpora (drop it)")
            if block.in_domain and block.env != self.env.name:
                raise ValueError(f"corpus {block.dir!r}: an in_domain corpus is recorded by the suite's env "
                                 f"{self.env.name!r}, not {block.env!r}; drop its env field")
        return self

    @property
    def compute_budgets(self) -> list[ComputeBudget]:
        """The ``compute_budget`` blocks as a list (one machine or several)."""
        if self.compute_budget is None:
            return []
        return list(self.compute_budget) if isinstance(self.compute_budget, list) else [self.compute_budget]

    @property
    def corpora(self) -> list[CorpusConfig]:
        """The ``corpus`` blocks as a list (a suite may give one block or several)."""
        if self.corpus is None:
            return []
        return list(self.corpus) if isinstance(self.corpus, list) else [self.corpus]

    def runs_pair(self, encoder: str, head: str) -> bool:
        """False when an ``exclude`` rule removes this encoder x head cell."""
        return not any(rule.matches(encoder, head) for rule in self.exclude)


# ---------------------------------------------------------------------------------------- loading
@dataclass(frozen=True)
class RunSpec:
    """One cell of the matrix: an encoder x head x seed under the suite's env, algorithm and budget.

    ``checkpoint`` is the encoder checkpoint file to build with (an entry's ``checkpoint``, or the cache
    file its ``pretrain`` block trains), filled in by the runner; ``checkpoint_id`` identifies its content
    (the pretraining cache key, or the file's SHA-256) and is part of the run id, so a run is redone when
    its encoder's weights change, but not when the file moves.
    """

    suite: str
    encoder: EncoderRef
    head: PluginRef
    seed: int
    env: EnvConfig
    routes: tuple[Route, ...]
    route_file: str
    episode: EpisodeConfig
    algorithm: str
    #: the suite's algorithm options (its ``algorithm.options`` over the algorithm's defaults)
    algorithm_options: dict[str, Any]
    num_envs: int
    budget: Budget
    checkpoint: str | None = None
    checkpoint_id: str | None = None
    probe: ProbeConfig | None = None
    probe_data: str | None = None
    #: the probe's in-domain corpus (``probe.in_domain``, resolved), or None
    probe_in_domain_data: str | None = None
    evaluation: EvaluationConfig = EvaluationConfig()
    suite_file: str | None = None
    exclude: tuple[ExcludeRule, ...] = ()
    control: bool = False
    #: subprocesses stepping the envs (the suite's ``resources.env_workers``): speed only, not in the run id
    env_workers: int = 0
    #: what the suite's ``algorithm.head_options`` rules set for this run's head (over ``algorithm_options``)
    head_algorithm_options: dict[str, Any] = dataclass_field(default_factory=dict)

    @property
    def run_algorithm_options(self) -> dict[str, Any]:
        """The options this run's algorithm gets: the suite's, with its head's ``head_options`` over them."""
        return {**self.algorithm_options, **self.head_algorithm_options}

    @property
    def reward(self) -> RewardCoefficients:
        return RewardCoefficients(self.episode.reward.lane_invasion, self.episode.reward.collision)

    def resolved_config(self) -> dict[str, Any]:
        """Everything that determines this run's outcome, as plain JSON-able data (hashed into its id)."""
        config = {
            "suite": self.suite,
            "encoder": self.encoder.identity(),
            "head": self.head.model_dump(),
            "seed": self.seed,
            "env": self.env.model_dump(),
            "routes": {"file": Path(self.route_file).name, "ids": [r.route_id for r in self.routes]},
            "episode": self.episode.model_dump(),
            "algorithm": {"name": self.algorithm, "options": self.algorithm_options},
            "num_envs": self.num_envs,
            "budget": {"episodes": self.budget.episodes, "env_steps": self.budget.env_steps},
            "evaluation": self.evaluation.model_dump(),
        }
        if self.head_algorithm_options:
            # beside the suite's options, not merged into them: `report` reads `algorithm` as the experiment's
            # (alike in every run of the suite) and `head_*` keys as part of the head's entry
            config["head_algorithm_options"] = dict(self.head_algorithm_options)
        if self.checkpoint_id is not None:
            config["encoder_checkpoint"] = self.checkpoint_id
        if self.probe is not None:  # only when asked for, so runs without a probe keep their ids
            config["probe"] = self.probe.model_dump(exclude_none=True)  # no `targets`: ids as before it
        return config  # not `exclude`: a new rule must not change the ids of the cells it leaves alone


@dataclass(frozen=True)
class Suite:
    """A validated suite and where it came from."""

    config: SuiteConfig
    path: Path
    routes: tuple[Route, ...]
    route_file: Path
    algorithm_options: dict[str, Any]
    lines: dict[tuple[str | int, ...], int | str]

    def error(self, loc: Sequence[str | int], message: str) -> SuiteError:
        """A :class:`SuiteError` pointing at ``loc`` (a key path such as ``("encoders", 0, "options")``)."""
        return SuiteError(f"{_where(self.path, self.lines, loc)}: {_field(loc)}: {message}")

    def resolve_path(self, value: str) -> Path:
        """A path written in the suite, relative to the suite file's folder unless absolute."""
        path = Path(value).expanduser()
        return path if path.is_absolute() else self.path.parent / path

    def encoder_entries(self) -> list[tuple[tuple[str | int, ...], EncoderRef]]:
        """Every encoder entry with the key path it sits at: the ``encoders`` (index ``i`` of this list is
        ``("encoders", i)``), then each control's encoder (``("controls", j, "encoder")``)."""
        entries: list[tuple[tuple[str | int, ...], EncoderRef]] = [
            (("encoders", i), ref) for i, ref in enumerate(self.config.encoders)]
        entries += [(("controls", j, "encoder"), c.encoder) for j, c in enumerate(self.config.controls)]
        return entries

    def head_algorithm_options(self, head: str) -> dict[str, Any]:
        """What the ``head_options`` rules matching ``head`` set, in order (a later rule wins a key both
        set); the runs of ``head`` take these over the suite's ``algorithm_options``."""
        options: dict[str, Any] = {}
        for rule in self.config.algorithm.head_options:
            if rule.matches(head):
                options.update(rule.options)
        return options

    def runs(self) -> list[RunSpec]:
        """The ``controls`` x seeds first (cheap, and they say whether the budget suffices), then the matrix
        encoders x heads x seeds, in that nesting order, less the ``exclude`` cells."""
        c = self.config
        cells = [(control.encoder, control.head, True) for control in c.controls]
        cells += [(encoder, head, False) for encoder in c.encoders for head in c.heads
                  if c.runs_pair(encoder.name, head.name)]
        return [
            RunSpec(
                suite=c.suite,
                encoder=encoder,
                head=head,
                seed=seed,
                env=c.env,
                routes=self.routes,
                route_file=str(self.route_file),
                episode=c.episode,
                algorithm=c.algorithm.name,
                algorithm_options=self.algorithm_options,
                num_envs=c.num_envs,
                budget=Budget(c.budget.episodes, c.budget.env_steps),
                probe=c.probe,
                probe_data=str(self.path.parent / c.probe.data) if c.probe else None,
                probe_in_domain_data=str(self.path.parent / c.probe.in_domain) if c.probe and c.probe.in_domain
                else None,
                evaluation=c.evaluation,
                suite_file=str(self.path),
                exclude=tuple(c.exclude),
                control=control,
                env_workers=c.resources.env_workers if c.resources else 0,
                head_algorithm_options=self.head_algorithm_options(head.name),
            )
            for encoder, head, control in cells
            for seed in c.seeds
        ]


def parse_overrides(overrides: Iterable[str]) -> list[tuple[list[str], Any]]:
    """Parse ``--set dotted.key=yaml_value`` strings into (path, value) pairs."""
    parsed = []
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip() or any(not part for part in key.split(".")):
            raise SuiteError(
                f"--set {item!r}: expected dotted.key=value, for example --set budget.episodes=20 "
                "or --set env.options.image_size=32"
            )
        try:
            value = _yaml(raw) if raw.strip() else ""
        except yaml.YAMLError as err:
            raise SuiteError(f"--set {item!r}: the value is not valid YAML ({err})") from None
        parsed.append((key.strip().split("."), value))
    return parsed


def apply_overrides(data: dict[str, Any], overrides: Sequence[tuple[list[str], Any]]) -> dict[str, Any]:
    """Return a copy of ``data`` with each (path, value) set; list items are addressed by index."""
    data = copy.deepcopy(data)
    for path, value in overrides:
        node: Any = data
        for depth, part in enumerate(path):
            last = depth == len(path) - 1
            where = ".".join(path[: depth + 1])
            if isinstance(node, list):
                if not part.isdigit() or int(part) >= len(node):
                    raise SuiteError(
                        f"--set {'.'.join(path)}: {where!r} indexes a list of {len(node)} item(s); "
                        f"use an index 0..{len(node) - 1}"
                    )
                index = int(part)
                if last:
                    node[index] = value
                else:
                    if isinstance(node[index], str):  # a bare plugin name grows into {name, options}
                        node[index] = {"name": node[index]}
                    node = node[index]
            elif isinstance(node, dict):
                if last:
                    node[part] = value
                else:
                    node = node.setdefault(part, {})
            else:
                parent = ".".join(path[:depth])
                raise SuiteError(
                    f"--set {'.'.join(path)}: {parent!r} is a {type(node).__name__}, not a mapping or list"
                )
    return data


def _line_index(text: str) -> dict[tuple[str | int, ...], int | str]:
    """Map each key path in a YAML document to its 1-based line, for error messages."""
    lines: dict[tuple[str | int, ...], int | str] = {}

    def walk(node: yaml.Node, path: tuple[str | int, ...]) -> None:
        lines[path] = node.start_mark.line + 1
        if isinstance(node, yaml.MappingNode):
            for key, child in node.value:
                walk(child, (*path, key.value))
                lines[(*path, key.value)] = key.start_mark.line + 1
        elif isinstance(node, yaml.SequenceNode):
            for i, child in enumerate(node.value):
                walk(child, (*path, i))

    try:
        root = yaml.compose(text, Loader=_SuiteLoader)
    except yaml.YAMLError:
        return lines
    if root is not None:
        walk(root, ())
    return lines


def _where(path: Path, lines: dict[tuple[str | int, ...], int | str], loc: Sequence[str | int]) -> str:
    """``suite.yaml:12`` for the deepest part of ``loc`` that the file has, or ``suite.yaml (--set a.b)``
    where that part was set on the command line."""
    loc = tuple(loc)
    for end in range(len(loc), 0, -1):  # a value given by --set replaces what the file had there
        if isinstance(lines.get(loc[:end]), str):
            return f"{path} ({lines[loc[:end]]})"
    for end in range(len(loc), -1, -1):
        line = lines.get(loc[:end])
        if line is not None and not isinstance(line, str):
            # a field the file has, with something inside it given by --set: name both
            inside = [v for k, v in lines.items() if isinstance(v, str) and k[:len(loc)] == loc and loc]
            return f"{path}:{line}" + (f" ({', '.join(inside)})" if inside else "")
    return str(path)


def _field(loc: Sequence[str | int]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


_ALLOWED_TOP = ", ".join(SuiteConfig.model_fields)


def _describe(err: dict[str, Any]) -> str:
    """One pydantic error in words a suite author acts on."""
    kind, loc = err["type"], err["loc"]
    if kind == "extra_forbidden":
        parent_model = _model_at(loc[:-1])
        allowed = ", ".join(parent_model.model_fields) if parent_model else _ALLOWED_TOP
        return f"unknown key {loc[-1]!r}; allowed here: {allowed}"
    if kind == "missing":
        return "required field is missing"
    return f"{err['msg']} (got {err.get('input')!r})"


def _model_at(loc: Sequence[str | int]) -> type[BaseModel] | None:
    model: type[BaseModel] | None = SuiteConfig
    for part in loc:
        if isinstance(part, int) or model is None:
            continue
        field = model.model_fields.get(part)
        if field is None:
            return None
        annotation = field.annotation
        args = getattr(annotation, "__args__", ())
        candidates = [annotation, *args]
        model = next((c for c in candidates if isinstance(c, type) and issubclass(c, BaseModel)), None)
    return model


def load_suite(
    path: str | Path, overrides: Iterable[str] = (), registry: PluginRegistry | None = None
) -> Suite:
    """Read, override, validate and resolve a suite; raise :class:`SuiteError` on any problem.

    With a ``registry``, plugin names and algorithm option keys are checked against what is installed.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise SuiteError(f"{path}: cannot read suite file ({err.strerror or err})") from None
    try:
        data = _yaml(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark else str(path)
        raise SuiteError(f"{where}: not valid YAML: {getattr(err, 'problem', err)}") from None
    if not isinstance(data, dict):
        raise SuiteError(f"{path}: a suite is a YAML mapping with keys {_ALLOWED_TOP}")
    parsed = parse_overrides(overrides)
    data = apply_overrides(data, parsed)
    lines = _line_index(text)
    for keys, _ in parsed:  # a value given on the command line is blamed on its --set, not on a line
        lines[tuple(int(k) if k.isdigit() else k for k in keys)] = f"--set {'.'.join(keys)}"
    try:
        config = SuiteConfig.model_validate(data)
    except ValidationError as err:
        problems = []
        for e in err.errors():
            loc = tuple(part for part in e["loc"] if part not in UNION_TAGS)
            problems.append(f"{_where(path, lines, loc)}: {_field(loc)}: {_describe(e)}")
        raise SuiteError("invalid suite:\n  " + "\n  ".join(problems)) from None

    def fail(loc: Sequence[str | int], message: str) -> SuiteError:
        return SuiteError(f"{_where(path, lines, loc)}: {_field(loc)}: {message}")

    try:
        route_file = resolve_route_file(config.routes.file, relative_to=path.parent)
        available = load_routes(route_file)
    except RouteFileError as err:
        raise fail(("routes", "file"), str(err)) from None
    for i, route_id in enumerate(config.routes.ids):
        if route_id not in available:
            raise fail(
                ("routes", "ids", i),
                f"route {route_id!r} is not in {route_file.name}; it has ids {', '.join(available)}",
            )
    routes = tuple(available[i] for i in config.routes.ids)
    pairs = [(e.name, h.name) for e in config.encoders for h in config.heads]
    for i, rule in enumerate(config.exclude):
        if not any(rule.matches(*pair) for pair in pairs):
            raise fail(("exclude", i), f"{{encoder: {rule.encoder}, head: {rule.head}}} matches no encoder x head "
                                       "pair of this suite; remove the rule or fix its names")
    if config.exclude and not any(config.runs_pair(*pair) for pair in pairs):
        raise fail(("exclude",), "these rules remove every encoder x head pair; nothing would run")
    for i, control in enumerate(config.controls):
        pair = (control.encoder.name, control.head.name)
        if (pair in pairs and config.runs_pair(*pair)) or pair in [
                (c.encoder.name, c.head.name) for c in config.controls[:i]]:
            raise fail(("controls", i), f"{pair[0]} x {pair[1]} is already a row of this suite; a cell runs once")

    head_names = [h.name for h in config.heads] + [c.head.name for c in config.controls]
    for i, rule in enumerate(config.algorithm.head_options):
        if not any(rule.matches(name) for name in head_names):
            changed = [".".join(keys) for keys, _ in parsed if keys[0] in ("heads", "controls")]
            fix = (f"; the heads were changed by --set {', '.join(changed)}: drop the rules too with "
                   "--set algorithm.head_options=[]" if changed else "; remove the rule or fix the pattern")
            raise fail(("algorithm", "head_options", i, "heads"),
                       f"{rule.heads!r} matches no head of this suite (heads: "
                       f"{', '.join(dict.fromkeys(head_names))}){fix}")
    algorithm_options = dict(config.algorithm.options)
    if registry is not None:
        checks = [("env", config.env.name, ("env", "name"))]
        checks += [("encoder", e.name, ("encoders", i)) for i, e in enumerate(config.encoders)]
        checks += [("head", h.name, ("heads", i)) for i, h in enumerate(config.heads)]
        checks += [(kind, getattr(c, kind).name, ("controls", i, kind))
                   for i, c in enumerate(config.controls) for kind in ("encoder", "head")]
        checks += [("algorithm", config.algorithm.name, ("algorithm", "name"))]
        heads = [(("heads", j), h) for j, h in enumerate(config.heads)]
        heads += [(("controls", i, "head"), c.head) for i, c in enumerate(config.controls)]
        for loc, head in heads:
            if head.options:  # HeadSpec takes none: they would be silently dropped
                raise fail((*loc, "options"), f"head {head.name!r} takes no options (a head's sizes are its "
                           "name, e.g. avg2d_s or avg2d_xl); remove them, or register a head with those "
                           "settings under a name of its own")
        for kind, name, loc in checks:
            if is_class_path(name):  # imported here, so a bad one is blamed on its line
                try:
                    registry.get(kind, name)
                except PluginError as err:
                    raise fail(loc, str(err)) from None
            elif name not in registry.entries[kind]:
                raise fail(loc, unknown_name_message(kind, name, registry.names(kind)))
        defaults = dict(registry.get("algorithm", config.algorithm.name).defaults)
        keys = [(("algorithm", "options", key), key) for key in algorithm_options]
        keys += [(("algorithm", "head_options", i, "options", key), key)
                 for i, rule in enumerate(config.algorithm.head_options) for key in rule.options]
        for loc, key in keys:
            if key not in defaults:
                raise fail(loc, unknown_name_message(f"{config.algorithm.name} option", key, defaults))
        algorithm_options = {**defaults, **algorithm_options}
    return Suite(config, path, routes, route_file, algorithm_options, lines)
