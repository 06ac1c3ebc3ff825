"""A loaded suite and its runs: :class:`Suite` (the validated config, its file, routes and corpora) expands
the matrix encoders x heads x seeds (after the controls x seeds) into :class:`RunSpec` s, each a run's
whole resolved configuration, whose hash is the run id."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field as dataclass_field
from pathlib import Path
from typing import Any

from offenc_bench.contracts import Budget, RewardCoefficients
from offenc_bench.suite.errors import SuiteError, field_path, file_line
from offenc_bench.suite.routes import Route
from offenc_bench.suite.schema import (
    EncoderRef,
    EnvConfig,
    EpisodeConfig,
    EvaluationConfig,
    ExcludeRule,
    PluginRef,
    ProbeConfig,
    SuiteConfig,
)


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
    #: what the row does on the board (:data:`~offenc_bench.contracts.ROLES`, from the suite's ``roles:``);
    #: recorded in the result, not part of the run id
    role: str = "entry"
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
        return SuiteError(f"{file_line(self.path, self.lines, loc)}: {field_path(loc)}: {message}")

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
                role=c.role(encoder.name, control),
                env_workers=c.resources.env_workers if c.resources else 0,
                head_algorithm_options=self.head_algorithm_options(head.name),
            )
            for encoder, head, control in cells
            for seed in c.seeds
        ]
