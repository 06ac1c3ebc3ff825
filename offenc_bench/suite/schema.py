"""The suite YAML's schema: one pydantic model per block (routes, env, episode, encoders with their
``checkpoint`` or ``pretrain`` block, heads, algorithm, budget, probe, evaluation, resources, corpus,
controls, exclusions), strict (an unknown key is an error), with the allowed values and defaults each
field documents."""

from __future__ import annotations

import fnmatch
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, field_validator, model_validator

from offenc_bench.contracts import DEFAULT_ROLES, IDENTITY_FREE_LOOP_OPTIONS, role_of
from offenc_bench.safe_io import SAFE_NAME

# --------------------------------------------------------------------------------------------- schema
#: Seeds are what every seeded library takes (numpy, torch, Python): 0 to 2^32 - 1.
MAX_SEED = 2**32 - 1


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
    lane_invasion: float = Field(-2.0, allow_inf_nan=False)
    collision: float = Field(-30.0, allow_inf_nan=False)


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


class RolesConfig(_Strict):
    """Which encoders play the board's reference roles (:data:`~offenc_bench.contracts.ROLES`): ``floor``
    (an entry, the normalised AUC's 0), ``baseline`` (an entry, what P(improvement) compares against
    first) and ``reference`` (a control, whose learning decides the validity verdict and sets the AUC's
    1). A suite without such a row simply has no such reference; the tables then say so."""

    floor: str = Field(DEFAULT_ROLES["floor"], description="the entry encoder that is the normalised AUC's 0")
    baseline: str = Field(DEFAULT_ROLES["baseline"], description="the entry encoder P(improvement) compares "
                          "against first (the floor second)")
    reference: str = Field(DEFAULT_ROLES["reference"], description="the control encoder whose learning decides "
                           "the validity verdict and is the normalised AUC's 1")

    def as_dict(self) -> dict[str, str]:
        return {"floor": self.floor, "baseline": self.baseline, "reference": self.reference}


#: Tags of the ``corpus`` union (one block or a list): pydantic puts them in error locations, which the
#: suite's error messages leave out (``corpus.image_size``, ``corpus[1].fps``).
_ONE_CORPUS, _CORPUS_LIST = "<one corpus block>", "<corpus list>"


_ONE_BUDGET, _BUDGET_LIST = "<one compute budget>", "<compute budget list>"


UNION_TAGS = frozenset({_ONE_CORPUS, _CORPUS_LIST, _ONE_BUDGET, _BUDGET_LIST})


class SuiteConfig(_Strict):
    suite: str = Field(pattern=SAFE_NAME.pattern.join("^$"), description="suite name (used in directory names): "
                       "letters, digits, '-', '_' and '.', not starting with '.'")
    description: str = ""
    routes: RoutesConfig
    env: EnvConfig
    episode: EpisodeConfig = Field(default_factory=EpisodeConfig)
    encoders: list[EncoderRef] = Field(min_length=1)
    heads: list[PluginRef] = Field(min_length=1)
    exclude: list[ExcludeRule] = Field(default_factory=list, description="encoder x head pairs not to run")
    controls: list[ControlRef] = Field(default_factory=list, description="control rows (never ranked)")
    roles: RolesConfig = Field(default_factory=RolesConfig, description="which encoders are the floor, the "
                               "baseline and the reference control; not part of run ids")
    algorithm: AlgorithmConfig = Field(default_factory=AlgorithmConfig)
    seeds: list[Annotated[int, Field(ge=0, le=MAX_SEED)]] = Field(min_length=1)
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

    @model_validator(mode="after")
    def _roles_name_rows(self) -> SuiteConfig:
        """Roles written in the suite must name its rows: the floor and the baseline an entry, the reference
        a control (the defaults may name rows a suite does not have)."""
        entries = {ref.name for ref in self.encoders}
        controls = {c.encoder.name for c in self.controls}
        for role in self.roles.model_fields_set:
            name = getattr(self.roles, role)
            rows, where = (controls, "controls") if role == "reference" else (entries, "encoders")
            if name not in rows:
                raise ValueError(f"roles.{role}: {name!r} is not among the suite's {where} "
                                 f"({', '.join(sorted(rows)) or 'none'}); name one of them or drop the field")
        return self

    def role(self, encoder: str, control: bool) -> str:
        """The role (:data:`~offenc_bench.contracts.ROLES`) of this suite's row of ``encoder``."""
        return role_of(encoder, control, self.roles.as_dict())

    def runs_pair(self, encoder: str, head: str) -> bool:
        """False when an ``exclude`` rule removes this encoder x head cell."""
        return not any(rule.matches(encoder, head) for rule in self.exclude)
