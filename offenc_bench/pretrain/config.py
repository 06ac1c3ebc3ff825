"""The pretraining loop's settings: :class:`LoopConfig` (steps, batch, optimiser, schedule, precision,
snapshots), :data:`LOOP_FIELDS` (every loop and data option with its default and meaning), how a
pretrain block's settings split into loop settings and scheme options, and the augmentation they ask for.
A bad value raises :class:`OptionError` naming the option."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch

from offenc_bench.contracts import IDENTITY_FREE_LOOP_OPTIONS, EncoderSpec, PretrainScheme
from offenc_bench.options import unknown_option

OPTIMIZERS = ("adamw", "sgd")


PRECISIONS = ("auto", "fp32", "bf16", "fp16")


#: Warmup used when ``warmup_steps`` is null: this fraction of the steps.
WARMUP_FRACTION = 0.05


class OptionError(ValueError):
    """A bad loop or scheme option; ``key`` names it so a suite error can point at its line."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(message)
        self.key = key


@dataclass(frozen=True)
class LoopConfig:
    """The loop and data options of one pretraining run (see :data:`LOOP_FIELDS` for each one)."""

    steps: int = 1000
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.05
    warmup_steps: int | None = None
    optimizer: str = "adamw"
    grad_clip: float | None = None
    checkpoint_every: int = 200
    snapshot_every: int | None = None
    seed: int = 0
    device: str = "auto"
    precision: str = "auto"
    image_size: int = 64
    frames: int = 4
    frame_interval: float | None = None
    stride: int | None = None
    num_workers: int = 2
    split: str = "train"
    min_gap: int | None = None
    max_gap: int | None = None
    augment: dict[str, Any] | str = field(default_factory=dict)

    @classmethod
    def from_mapping(cls, options: Mapping[str, Any]) -> LoopConfig:
        """Validate ``options`` (unknown keys and bad values raise :class:`OptionError`) over the defaults."""
        for key, value in options.items():
            if key not in LOOP_FIELDS:
                raise OptionError(key, f"unknown loop option {key!r} (allowed: {', '.join(LOOP_FIELDS)})")
            _check_loop_value(key, value)
        return cls(**{k: (dict(v) if isinstance(v, Mapping) else v) for k, v in options.items()})

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def warmup(self) -> int:
        """Warmup steps actually used (``warmup_steps``, or 5% of ``steps`` when null)."""
        if self.warmup_steps is None:
            return int(round(WARMUP_FRACTION * self.steps))
        return self.warmup_steps


#: name -> (kind, constraint, help). Kinds: int (constraint = minimum), float (">0" or ">=0"), str,
#: choice (constraint = allowed values), mapping; a "?" suffix allows null.
LOOP_FIELDS: dict[str, tuple[str, Any, str]] = {
    "steps": ("int", 1, "optimizer steps (default 1000)"),
    "batch_size": ("int", 1, "samples per step (default 32; a pair sample holds two clips)"),
    "lr": ("float", ">0", "peak learning rate after warmup (default 1e-3)"),
    "weight_decay": ("float", ">=0", "decoupled weight decay on conv/linear weights, not norms or biases (0.05)"),
    "warmup_steps": ("int?", 0, "linear warmup from 0 to lr (default null: 5% of steps), then cosine to 0"),
    "optimizer": ("choice", OPTIMIZERS, "adamw (default) or sgd (momentum 0.9, nesterov)"),
    "grad_clip": ("float?", ">0", "clip the global gradient norm to this (default null: no clipping)"),
    "checkpoint_every": ("int", 1, "write the resume state every this many steps (default 200)"),
    "snapshot_every": ("int?", 1, "also keep an encoder checkpoint every this many steps and at step 0, "
                                  "<out>.step-NNNNNN.pt, for `offenc-bench probe-curve` (default null: none; "
                                  "not part of the checkpoint's identity)"),
    "seed": ("int", None, "seeds torch/numpy/random before the objective is built, and the data loader (0)"),
    "device": ("str", None, "auto (default: cuda when available, else cpu), cpu, cuda, cuda:1, ..."),
    "precision": ("choice", PRECISIONS, "auto (default: bf16 autocast on cuda if supported, else fp16 with "
                                        "a grad scaler; fp32 on cpu), fp32, bf16, fp16"),
    "image_size": ("int", 8, "clip height = width in pixels (default 64; a suite defaults it to the env's)"),
    "frames": ("int", 1, "frames per clip (default 4, the encoder contract)"),
    "frame_interval": ("float?", ">0", "seconds between a clip's frames (default null: 0.1 s, the envs' step, "
                                       "unless stride is given; a suite sets its env's step): with the videos' "
                                       "frame rate it fixes the stride"),
    "stride": ("int?", 1, "take every stride-th video frame (default null: frame_interval x the videos' fps; "
                          "given with frame_interval, the two must agree; frame folders have no fps and need it)"),
    "num_workers": ("int", None, "data loader worker processes (default 2)"),
    "split": ("str", None, "data split to train on: train (default), val, or all"),
    "min_gap": ("int?", 0, "pair sampling: fewest frames between the two clips' starts (default null: one clip)"),
    "max_gap": ("int?", 0, "pair sampling: most frames between the two clips' starts (default null: any)"),
    "augment": ("mapping", None, "AugmentConfig fields of offenc_bench.data (default {}: its SSL defaults), "
                                 "or the string none for plain centred clips"),
}


def _check_loop_value(key: str, value: Any) -> None:
    kind, constraint, help_text = LOOP_FIELDS[key]
    nullable = kind.endswith("?")
    kind = kind.rstrip("?")
    if value is None:
        if nullable:
            return
        raise OptionError(key, f"loop option {key!r} cannot be null ({help_text})")
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int) or (constraint is not None and value < constraint):
            bound = f" >= {constraint}" if constraint is not None else ""
            raise OptionError(key, f"loop option {key!r} must be an integer{bound}, got {value!r} ({help_text})")
    elif kind == "float":
        number = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
        if not number or (value < 0 if constraint == ">=0" else value <= 0):
            bound = " >= 0" if constraint == ">=0" else " > 0"
            raise OptionError(key, f"loop option {key!r} must be a number{bound}, got {value!r} ({help_text})")
    elif kind == "choice":
        if value not in constraint:
            raise OptionError(key, f"loop option {key!r} must be one of {list(constraint)}, got {value!r}")
    elif kind == "str":
        if not isinstance(value, str) or not value:
            raise OptionError(key, f"loop option {key!r} must be a non-empty string, got {value!r} ({help_text})")
    elif kind == "mapping" and not isinstance(value, Mapping) and value != "none":
        raise OptionError(key, f"loop option {key!r} must be a mapping or none, got {value!r} ({help_text})")


def scheme_of(spec: EncoderSpec) -> PretrainScheme:
    """The spec's pretraining scheme; a ``ValueError`` for encoders that are not pretrained offline."""
    if spec.pretrain is None:
        raise ValueError(f"encoder {spec.name!r} has no pretraining scheme (it is not trained offline)")
    return spec.pretrain


def _same_kind(default: Any, value: Any) -> bool:
    if default is None:
        return True
    if isinstance(default, bool):
        return isinstance(value, bool)
    if isinstance(default, int):
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(default, float):
        return isinstance(value, int | float) and not isinstance(value, bool)
    if isinstance(default, list | tuple):
        return isinstance(value, list | tuple)
    return isinstance(value, type(default))


def resolve_scheme_options(spec: EncoderSpec, options: Mapping[str, Any]) -> dict[str, Any]:
    """``scheme.defaults`` overlaid with ``options``; unknown keys and values of the wrong type raise.

    Value ranges are the objective's to check (its constructor raises ``ValueError``).
    """
    defaults = dict(scheme_of(spec).defaults)
    for key, value in options.items():
        if key not in defaults:
            raise OptionError(key, unknown_option(spec.name, key, defaults))
        if not _same_kind(defaults[key], value):
            raise OptionError(
                key, f"{spec.name} option {key!r} must be like its default {defaults[key]!r}, got {value!r}"
            )
    return {**defaults, **options}


def split_settings(spec: EncoderSpec, settings: Mapping[str, Any]) -> tuple[LoopConfig, dict[str, Any]]:
    """Split a flat mapping of loop and scheme options (a suite's ``pretrain:`` block without ``data``).

    Loop names (:data:`LOOP_FIELDS`) and the scheme's option names are disjoint by construction of the
    built-in schemes; a scheme option shadowing a loop name would be unreachable, so it is an error.
    """
    scheme = scheme_of(spec)
    clash = sorted(set(scheme.defaults) & set(LOOP_FIELDS))
    if clash:
        raise ValueError(f"{spec.name} scheme options {clash} shadow loop options of the same name; rename them")
    loop = {k: v for k, v in settings.items() if k in LOOP_FIELDS}
    rest = {k: v for k, v in settings.items() if k not in LOOP_FIELDS}
    for key in rest:
        if key not in scheme.defaults:
            import difflib

            known = [*LOOP_FIELDS, *scheme.defaults]
            close = difflib.get_close_matches(key, known, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise OptionError(
                key,
                f"unknown pretraining option {key!r}{hint} (loop: {', '.join(LOOP_FIELDS)}; "
                f"{spec.name}: {', '.join(scheme.defaults) or 'none'})",
            )
    return LoopConfig.from_mapping(loop), resolve_scheme_options(spec, rest)


def augment_config(cfg: LoopConfig, defaults: Mapping[str, Any] | None = None) -> Any:
    """The data module's ``AugmentConfig`` for ``cfg.augment`` over the scheme's ``defaults`` (its
    ``PretrainScheme.augment``; YAML lists become the tuples it wants)."""
    from offenc_bench.data import AugmentConfig

    if cfg.augment == "none":
        return AugmentConfig.none()
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in {**(defaults or {}), **dict(cfg.augment)}.items()}
    allowed = [f.name for f in dataclasses.fields(AugmentConfig)]
    for key in values:
        if key not in allowed:
            raise OptionError("augment", f"unknown augment option {key!r} (allowed: {', '.join(allowed)})")
    try:
        return AugmentConfig(**values)
    except (TypeError, ValueError) as err:
        raise OptionError("augment", f"loop option 'augment': {err}") from None


def run_config(cfg: LoopConfig, scheme: PretrainScheme, data_config: Mapping[str, Any] | None,
               device: torch.device | None = None) -> dict[str, Any]:
    """The checkpoint's ``config``: loop options, the scheme's sampling and flip rule, data settings
    (not ``snapshot_every``: keeping snapshots changes no weight, so it must not change the checkpoint's id)."""
    loop = {k: v for k, v in cfg.as_dict().items() if k not in IDENTITY_FREE_LOOP_OPTIONS}
    config = {**loop, "sampling": scheme.sampling, "hflip": scheme.hflip, **(data_config or {})}
    if device is not None:
        config["device"] = str(device)
    return config
