"""The offline pretraining loop shared by every scheme (MoCo, BYOL, DPC, VAE, YOLOPv2, third parties).

A scheme (:class:`~offenc_bench.contracts.PretrainScheme`) only says how samples are drawn and what the
loss is; this module owns everything else, readable top to bottom in :func:`pretrain`:

    seed -> build encoder -> build objective -> AdamW (no decay on norms and biases)
    for each step: batch -> linear-warmup + cosine LR -> autocast forward -> backward (grad scaler for
                   fp16) -> optional gradient clipping -> optimizer step -> objective.after_step(step)
                   -> every `checkpoint_every` steps: resume state
    end: encoder checkpoint (see :mod:`offenc_bench.pretrain.checkpoints`), losses.csv, losses.png

Files, for ``out = DIR/moco.pt``: ``moco.pt`` (the encoder checkpoint, written once, at the end),
``moco.state.pt`` (objective, optimizer, grad scaler, RNG states, step and loss history: what a resume
needs; deleted when ``moco.pt`` is complete), ``moco.losses.csv`` and ``moco.losses.png``. Every file is
written atomically and loaded with ``weights_only=True``.

Resume: a run that stopped (crash, Ctrl-C, pre-emption) restarts from its last resume state and
continues the same curve: the same LR schedule position, optimizer moments, EMA target, queue, RNG
states and loss history. The batch iterator is the caller's: to reproduce an uninterrupted run exactly
it must yield what the uninterrupted one would have from that step on (:func:`pretrain_from_data`
reseeds the data loader from the step instead, so no clip is replayed). A state or checkpoint written by
another configuration is refused, never mixed in.

:data:`LOOP_FIELDS` documents every loop and data option with its default.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import random
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from torch import nn

from offenc_bench.console import LogTicker, log_console
from offenc_bench.contracts import IDENTITY_FREE_LOOP_OPTIONS, EncoderSpec, PretrainScheme
from offenc_bench.locking import exclusive
from offenc_bench.options import unknown_option
from offenc_bench.pretrain.checkpoints import (
    LOSSES_CSV_SUFFIX,
    LOSSES_PNG_SUFFIX,
    STATE_FORMAT,
    STATE_SUFFIX,
    VERSION,
    encoder_checkpoint,
    identity,
    identity_key,
    identity_of,
    metadata,
    read_encoder_checkpoint,
    read_state,
    require_same,
    save_atomic,
    sidecar,
    write_bytes_atomic,
)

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


# ----------------------------------------------------------------------------------- options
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


# --------------------------------------------------------------------------- schedule, device
def lr_at(step: int, cfg: LoopConfig) -> float:
    """Learning rate of 0-based ``step``: linear warmup to ``lr``, then cosine to 0 at ``steps``."""
    warmup = cfg.warmup
    if step < warmup:
        return cfg.lr * (step + 1) / warmup
    span = max(1, cfg.steps - warmup)
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warmup) / span)))


def resolve_device(name: str) -> torch.device:
    """``auto`` -> cuda when available, else cpu; anything else as torch reads it."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(name)
    except (RuntimeError, ValueError) as err:
        raise OptionError("device", f"loop option 'device': {err}") from None


def autocast_dtype(device: torch.device, precision: str) -> torch.dtype | None:
    """The autocast dtype, or ``None`` for plain fp32 (``auto`` is fp32 on anything but cuda)."""
    if precision == "fp32" or (precision == "auto" and device.type != "cuda"):
        return None
    if precision == "auto":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return torch.bfloat16 if precision == "bf16" else torch.float16


def _optimizer(objective: nn.Module, cfg: LoopConfig) -> torch.optim.Optimizer:
    """AdamW (or SGD) with weight decay on conv/linear weights only: decaying norm gains and biases
    towards 0 only fights the normalisation (the usual practice since Goyal et al. 2017)."""
    decay, no_decay = [], []
    for param in objective.parameters():
        if param.requires_grad:
            (decay if param.dim() > 1 else no_decay).append(param)
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(groups, lr=cfg.lr, momentum=0.9, nesterov=True)
    return torch.optim.AdamW(groups, lr=cfg.lr)


def seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _rng_state() -> dict[str, Any]:
    # numpy's state holds an ndarray, which weights_only refuses: store it as a list of ints.
    np_state = np.random.get_state()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "python": list(random.getstate()[1]),
        "python_version": random.getstate()[0],
        "python_gauss": random.getstate()[2],
        "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate((state["python_version"], tuple(state["python"]), state["python_gauss"]))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])


def count_clips(batch: Mapping[str, Any]) -> int:
    """Clips ``(3, T, H, W)`` in a batch: ``clips`` + ``positives`` (pair) or ``B * N`` blocks (sequence)."""
    total = 0
    for key in ("clips", "positives", "blocks"):
        value = batch.get(key)
        if isinstance(value, torch.Tensor):
            total += value.shape[0] * (value.shape[1] if value.dim() == 6 else 1)
    return total


# ------------------------------------------------------------------------------------ curves
class History:
    """Per-step loss, learning rate, elapsed time and the objective's named numbers (weights_only safe)."""

    BASE = ("step", "loss", "lr", "time_s")

    def __init__(self, columns: Mapping[str, list[float]] | None = None) -> None:
        self.columns: dict[str, list[float]] = {k: list(v) for k, v in (columns or {}).items()}
        for key in self.BASE:
            self.columns.setdefault(key, [])

    def __len__(self) -> int:
        return len(self.columns["step"])

    def append(self, step: int, loss: float, lr: float, time_s: float, metrics: Mapping[str, float]) -> None:
        n = len(self)
        row = {"step": float(step), "loss": loss, "lr": lr, "time_s": time_s, **metrics}
        for key, value in row.items():
            # a metric first seen now is NaN for the earlier steps, so all columns stay aligned
            self.columns.setdefault(key, [math.nan] * n).append(float(value))
        for key, values in self.columns.items():
            if len(values) == n:
                values.append(math.nan)

    def losses(self) -> list[float]:
        return list(self.columns["loss"])

    def write_csv(self, path: Path) -> None:
        from offenc_bench.results.atomic import write_atomic

        names = list(self.columns)
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(names)
        for i in range(len(self)):
            row = []
            for name in names:
                value = self.columns[name][i]
                row.append(int(value) if name == "step" else ("" if math.isnan(value) else repr(value)))
            writer.writerow(row)
        write_atomic(path, buffer.getvalue())

    def write_png(self, path: Path, title: str) -> None:
        """Loss (raw and a moving average), each logged number, and the learning rate, one panel each."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        steps = np.asarray(self.columns["step"])
        panels = ["loss", *[k for k in self.columns if k not in self.BASE], "lr"]
        fig = Figure(figsize=(7, 2.2 * len(panels)), constrained_layout=True)
        FigureCanvasAgg(fig)
        axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
        window = max(1, len(self) // 50)
        for ax, name in zip(axes, panels, strict=True):
            values = np.asarray(self.columns[name], dtype=float)
            ax.plot(steps, values, lw=0.6, alpha=0.4 if window > 1 and name != "lr" else 1.0, color="C0")
            if window > 1 and name != "lr" and len(values) >= window:
                smooth = np.convolve(np.nan_to_num(values), np.ones(window) / window, mode="valid")
                ax.plot(steps[window - 1:], smooth, lw=1.4, color="C1", label=f"mean of {window}")
                ax.legend(loc="upper right", fontsize=7)
            ax.set_ylabel(name)
            ax.grid(alpha=0.3)
        axes[0].set_title(title, fontsize=9)
        axes[-1].set_xlabel("step")
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", dpi=100)
        write_bytes_atomic(path, buffer.getvalue())


# -------------------------------------------------------------------------------------- loop
Batches = Iterator[Mapping[str, Any]] | Callable[[int], Iterator[Mapping[str, Any]]]
#: ``on_step(steps_done, total_steps, smoothed_loss, clips_per_s)``, after every optimizer step (the Ray
#: executor's progress display uses it where no progress bar can be drawn).
StepCallback = Callable[[int, int, float, float], None]
#: Called as ``on_state(path, step)`` after each resume state is written (the Ray executor's driver mode
#: ships it to the driver, so a retry on another node resumes from it).
StateCallback = Callable[[Path, int], None]


class _Bar:
    """The rich progress bar: step M/N, smoothed loss, clips/s, elapsed and remaining time."""

    def __init__(self, label: str, total: int, done: int, console: Console | None, enabled: bool,
                 on_step: StepCallback | None = None) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.progress = Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
            TextColumn("loss {task.fields[loss]}"), TextColumn("{task.fields[rate]} clips/s"),
            TimeElapsedColumn(), TimeRemainingColumn(),
            console=console or log_console(), disable=not enabled,
        )
        self.task = self.progress.add_task(label, total=total, completed=done, loss="-", rate="-")
        self.label = label
        self.tick = LogTicker(self.progress.console) if enabled else None
        self.loss: float | None = None
        self.rate: float | None = None
        self.total, self.done, self.on_step = total, done, on_step

    def __enter__(self) -> _Bar:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.progress.__exit__(*exc)

    def step(self, loss: float, clips: int, seconds: float) -> None:
        # exponential averages: the raw per-step numbers jump too much to read
        self.loss = loss if self.loss is None else 0.9 * self.loss + 0.1 * loss
        rate = clips / max(seconds, 1e-9)
        self.rate = rate if self.rate is None else 0.9 * self.rate + 0.1 * rate
        self.progress.update(self.task, advance=1, loss=f"{self.loss:.4f}", rate=f"{self.rate:.1f}")
        self.done += 1
        if self.tick is not None:
            self.tick(f"{self.label}: step {self.done:,}/{self.total:,}, loss {self.loss:.4f}, {self.rate:.1f} clips/s")
        if self.on_step is not None:
            self.on_step(self.done, self.total, self.loss, self.rate)


def pretrain(
    spec: EncoderSpec,
    encoder_options: Mapping[str, Any],
    scheme_options: Mapping[str, Any],
    loop_config: LoopConfig | Mapping[str, Any],
    batches: Batches,
    out: str | Path,
    resume: bool = True,
    *,
    data_fingerprint: str = "",
    data_config: Mapping[str, Any] | None = None,
    console: Console | None = None,
    progress: bool = True,
    on_step: StepCallback | None = None,
    on_state: StateCallback | None = None,
) -> Path:
    """Pretrain ``spec``'s encoder with its scheme and write the encoder checkpoint ``out``.

    Args:
        spec: an encoder with a :class:`~offenc_bench.contracts.PretrainScheme`.
        encoder_options: options for ``spec.build`` (width, norm, ...).
        scheme_options: overlay of ``spec.pretrain.defaults`` (unknown keys raise :class:`OptionError`).
        loop_config: a :class:`LoopConfig` or a mapping of its fields.
        batches: an endless iterator of batch dicts in the scheme's sampling format (see
            :class:`~offenc_bench.contracts.PretrainObjective`), or ``batches(start_step) -> iterator``,
            called only when there are steps left to train (so nothing is loaded when ``out`` is done).
        out: the encoder checkpoint to write; sidecars ``<stem>.state.pt``, ``.losses.csv``,
            ``.losses.png`` go next to it.
        resume: continue from ``<stem>.state.pt`` when it exists, and return at once when ``out`` already
            holds this configuration's checkpoint; ``False`` starts from step 0 and replaces both.
        data_fingerprint: the data source's fingerprint, recorded and part of the identity.
        data_config: extra data settings recorded in the checkpoint's ``config`` (e.g. the data path).
        console: where the progress bar goes (default: stderr).
        progress: show the progress bar.
        on_step: called after every optimizer step (see :data:`StepCallback`).
        on_state: called after every resume state written (see :data:`StateCallback`).

    Returns:
        ``out``.

    Raises:
        OptionError: a bad loop or scheme option.
        CheckpointError: ``out`` or its resume state belongs to another configuration.
        FloatingPointError: the loss became NaN or infinite (lower ``lr`` or set ``grad_clip``).
    """
    scheme = scheme_of(spec)
    cfg = loop_config if isinstance(loop_config, LoopConfig) else LoopConfig.from_mapping(loop_config)
    options = resolve_scheme_options(spec, scheme_options)
    out = Path(out)
    state_path = sidecar(out, STATE_SUFFIX)
    device = resolve_device(cfg.device)
    amp_dtype = autocast_dtype(device, cfg.precision)

    # Seed before the objective draws its initial weights (heads, predictor, decoder, queue).
    seed_all(cfg.seed)
    encoder = spec.build(**encoder_options)
    resolved = dict(getattr(encoder, "options", None) or encoder_options)
    objective = scheme.build_objective(encoder, options)
    config = _run_config(cfg, scheme, data_config, device)
    ident = identity(spec.name, resolved, options, config, data_fingerprint)

    if resume and out.exists():
        require_same(out, identity_of(metadata(read_encoder_checkpoint(out))), ident, "encoder checkpoint")
        state_path.unlink(missing_ok=True)  # a state left by a crash after the checkpoint was written
        return out

    if hasattr(objective, "prepare"):  # layers sized by the clips (the oracle's read-out) exist before the optimizer
        objective.prepare(cfg.image_size, cfg.frames)
    objective.to(device)
    optimizer = _optimizer(objective, cfg)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    scaler = torch.amp.GradScaler(device.type, enabled=amp_dtype == torch.float16 and device.type == "cuda")
    start, history, elapsed_before = 0, History(), 0.0
    if resume and state_path.exists():
        state = read_state(state_path)
        require_same(state_path, state["identity"], ident, "resume state")
        objective.load_state_dict(state["objective"])
        optimizer.load_state_dict(state["optimizer"])
        if state.get("scaler"):
            scaler.load_state_dict(state["scaler"])
        _set_rng_state(state["rng"])
        start, history, elapsed_before = int(state["step"]), History(state["history"]), float(state["elapsed_s"])
    iterator = batches(start) if callable(batches) else batches

    def save_state(step: int, elapsed: float) -> None:
        save_atomic({
            "format": STATE_FORMAT, "version": VERSION, "identity": ident, "step": step,
            "objective": objective.state_dict(), "optimizer": optimizer.state_dict(),
            "scaler": scaler.state_dict() if scaler.is_enabled() else None, "rng": _rng_state(),
            "history": history.columns, "elapsed_s": elapsed,
        }, state_path)
        history.write_csv(sidecar(out, LOSSES_CSV_SUFFIX))
        if on_state is not None:
            on_state(state_path, step)

    def snapshot(step: int) -> None:
        if cfg.snapshot_every and step % cfg.snapshot_every == 0 and not snapshot_path(out, step).exists():
            save_atomic(encoder_checkpoint(
                scheme=spec.name, encoder_options=resolved, scheme_options=options, config=config,
                data_fingerprint=data_fingerprint, step=step, state_dict=encoder.state_dict(),
                summary={"snapshot_of": out.name},
            ), snapshot_path(out, step))

    snapshot(start)  # step 0: the initialisation, where a probe-vs-steps curve starts
    autocast = (torch.autocast(device.type, dtype=amp_dtype) if amp_dtype is not None else nullcontext())
    objective.train()
    clock = time.perf_counter()
    clips_seen = 0
    with _Bar(f"pretrain {spec.name}", cfg.steps, start, console, progress, on_step) as bar:
        for step in range(start, cfg.steps):
            tick = time.perf_counter()
            try:
                batch = next(iterator)
            except StopIteration:
                raise ValueError(
                    f"the batch iterator ended at step {step} of {cfg.steps}; pretrain needs an endless "
                    "iterator (offenc_bench.data.make_loader gives one)"
                ) from None
            batch = {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v
                     for k, v in batch.items()}
            lr = lr_at(step, cfg)
            for group in optimizer.param_groups:
                group["lr"] = lr
            with autocast:
                loss, logged = objective(batch)
            value = float(loss.detach())
            if not math.isfinite(value):
                raise FloatingPointError(
                    f"pretrain {spec.name}: the loss is {value} at step {step + 1} (lr {lr:.3g}, logged "
                    f"{dict(logged)}); lower the loop option 'lr' or set 'grad_clip'"
                )
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            if cfg.grad_clip is not None:
                scaler.unscale_(optimizer)
                nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            scaler.step(optimizer)
            scaler.update()
            objective.after_step(step + 1)

            now = time.perf_counter()
            clips = count_clips(batch)
            clips_seen += clips
            history.append(step + 1, value, lr, elapsed_before + now - clock, {k: float(v) for k, v in logged.items()})
            bar.step(value, clips, now - tick)
            if (step + 1) % cfg.checkpoint_every == 0 and step + 1 < cfg.steps:
                save_state(step + 1, elapsed_before + now - clock)
            if step + 1 < cfg.steps:
                snapshot(step + 1)

    session = time.perf_counter() - clock
    losses = history.losses()
    k = max(1, min(20, len(losses) // 10))
    summary = {
        "loss_start": float(np.mean(losses[:k])) if losses else math.nan,
        "loss_end": float(np.mean(losses[-k:])) if losses else math.nan,
        "wall_time_s": elapsed_before + session,
        "clips_per_s": clips_seen / session if clips_seen else math.nan,
        "device": str(device),
        "precision": str(amp_dtype).removeprefix("torch.") if amp_dtype else "fp32",
        # a resumed pretraining says from where (run_plan's loader is reseeded there, so its weights are
        # not an uninterrupted run's: see loader_seed)
        **({"resumed_from_step": start} if start else {}),
    }
    save_atomic(encoder_checkpoint(
        scheme=spec.name, encoder_options=resolved, scheme_options=options, config=config,
        data_fingerprint=data_fingerprint, step=cfg.steps, state_dict=encoder.state_dict(), summary=summary,
    ), out)
    history.write_csv(sidecar(out, LOSSES_CSV_SUFFIX))
    history.write_png(sidecar(out, LOSSES_PNG_SUFFIX), f"{spec.name}: {out.name}")
    state_path.unlink(missing_ok=True)
    return out


def snapshot_path(out: str | Path, step: int) -> Path:
    """Where the snapshot of step ``step`` of the checkpoint ``out`` is kept (``snapshot_every``)."""
    out = Path(out)
    return out.with_name(f"{out.stem}.step-{step:06d}{out.suffix}")


def snapshots(out: str | Path) -> list[tuple[int, Path]]:
    """``(step, path)`` of every snapshot of checkpoint ``out``, by step (the final checkpoint not included)."""
    out = Path(out)
    found = []
    for path in out.parent.glob(f"{out.stem}.step-*{out.suffix}"):
        step = path.name.removeprefix(f"{out.stem}.step-").removesuffix(out.suffix)
        if step.isdigit():
            found.append((int(step), path))
    return sorted(found)


# ------------------------------------------------------------------------- helpers for schemes
def ema_copy(module: nn.Module) -> nn.Module:
    """A frozen copy of ``module`` to serve as an EMA target / momentum key encoder."""
    import copy

    target = copy.deepcopy(module)
    target.requires_grad_(False)
    return target


@torch.no_grad()
def ema_update(target: nn.Module, online: nn.Module, momentum: float) -> None:
    """``target = momentum * target + (1 - momentum) * online`` for parameters; buffers (BatchNorm
    running statistics, counters) are copied, since averaging a counter or a variance estimate means
    nothing and the online ones are the current estimates."""
    for t, o in zip(target.parameters(), online.parameters(), strict=True):
        t.lerp_(o.detach(), 1.0 - momentum)
    for t, o in zip(target.buffers(), online.buffers(), strict=True):
        t.copy_(o)


# ------------------------------------------------------------------------------- from a data folder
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


def loader_seed(seed: int, start: int) -> int:
    """The data loader's seed for a run (re)started at step ``start``: the run's seed from step 0, else a
    stream of its own, so a resumed run does not replay the clips it has already trained on."""
    return seed if start == 0 else (seed * 1_000_003 + start) % 2**31


@dataclass(frozen=True)
class PretrainPlan:
    """A pretraining run on a data folder, resolved but not started: what it would write and why.

    Attributes:
        spec: the encoder (with its scheme).
        data: the data folder or file.
        encoder_options: the build options as given (``spec.build(**encoder_options)``).
        config: the loop and data options.
        scheme_options: the resolved scheme options.
        loader_options: the keyword arguments for ``make_loader`` besides the source and seed.
        data_config: what the checkpoint records about the data (path, resolved augmentation).
        fingerprint: the data source's fingerprint.
        identity: what determines the weights (:func:`~offenc_bench.pretrain.checkpoints.identity`); ``key`` is its
            hash.
        source: the opened ``VideoSource`` (probed once; the loader reuses it).
    """

    spec: EncoderSpec
    data: Path
    encoder_options: dict[str, Any]
    config: LoopConfig
    scheme_options: dict[str, Any]
    loader_options: dict[str, Any]
    data_config: dict[str, Any]
    fingerprint: str
    identity: dict[str, Any]
    source: Any

    @property
    def key(self) -> str:
        return identity_key(self.identity)


def check_pretrain_options(
    spec: EncoderSpec,
    encoder_options: Mapping[str, Any],
    settings: Mapping[str, Any],
    device: str | None = None,
) -> tuple[LoopConfig, dict[str, Any], dict[str, Any]]:
    """Check a pretraining block's options without its data: loop and scheme options, encoder options.

    The encoder and the objective are built once, so option values the plugin rejects fail here.
    Returns the loop config, the resolved scheme options and the encoder's resolved build options.

    Raises:
        OptionError: a bad loop or scheme option (``err.key`` names it).
        ValueError, TypeError: encoder options the plugin rejects.
    """
    cfg, options = split_settings(spec, settings)
    if device is not None:
        cfg = dataclasses.replace(cfg, device=device)
    scheme = scheme_of(spec)
    if scheme.sampling == "sequence" and "blocks" not in options:
        # The sequence sampler's N is the scheme's to choose (DPC's `blocks`): predicting k future blocks
        # needs more than k of them.
        raise ValueError(f"scheme {spec.name!r} samples sequences but has no 'blocks' option to size them")
    encoder = spec.build(**encoder_options)
    resolved = dict(getattr(encoder, "options", None) or encoder_options)
    try:
        scheme.build_objective(encoder, options)  # the objective checks its options' values
    except (ValueError, TypeError) as err:
        # point at the option the message quotes, if any, so a suite error lands on its line
        key = next((k for k in options if repr(k) in str(err)), "")
        raise OptionError(key, f"{spec.name} scheme: {err}") from None
    return cfg, options, resolved


def plan_pretraining(
    spec: EncoderSpec,
    data: str | Path,
    encoder_options: Mapping[str, Any],
    settings: Mapping[str, Any],
    device: str | None = None,
) -> PretrainPlan:
    """Validate everything a run on ``data`` needs, open the source, and compute the run's identity.

    Options are checked first (:func:`check_pretrain_options`), then the data against the sampling.

    Raises:
        OptionError: a bad loop or scheme option (``err.key`` names it; ``"data"`` when the folder is
            missing, holds no readable video, or does not fit the split / sampling).
        ValueError, TypeError: encoder options the plugin rejects.
    """
    from offenc_bench.data import make_loader, open_source
    from offenc_bench.data.frame_rate import clip_stride

    cfg, options, resolved = check_pretrain_options(spec, encoder_options, settings, device)
    scheme = scheme_of(spec)
    augment = augment_config(cfg, scheme.augment)
    try:
        source = open_source(data)
    except (FileNotFoundError, ValueError) as err:
        raise OptionError("data", f"pretraining data {str(data)!r}: {err}") from None
    try:
        stride = clip_stride(source, cfg.frame_interval, cfg.stride)
    except ValueError as err:
        raise OptionError("stride" if cfg.stride is not None else "frame_interval", str(err)) from None
    loader_options: dict[str, Any] = {
        "image_size": cfg.image_size, "frames": cfg.frames, "stride": stride, "batch_size": cfg.batch_size,
        "num_workers": cfg.num_workers, "augment": augment, "hflip": scheme.hflip,
        "split": None if cfg.split == "all" else cfg.split, "min_gap": cfg.min_gap, "max_gap": cfg.max_gap,
    }
    if scheme.sampling == "sequence":
        loader_options["blocks"] = options["blocks"]
    if scheme.targets:
        loader_options["targets"] = True
    try:
        # make_loader checks the split and the sampling options against the source; it starts no worker
        make_loader(source, scheme.sampling, seed=cfg.seed, **loader_options)
    except (FileNotFoundError, ValueError) as err:
        raise OptionError("data", f"pretraining data {str(data)!r}: {err}") from None
    # the stride actually used (derived from the frame interval and the videos' fps) names the weights too
    data_config = {"data": str(Path(data)), "augment": augment.as_dict(), "stride": stride}
    fingerprint = source.fingerprint()
    ident = identity(spec.name, resolved, options, _run_config(cfg, scheme, data_config), fingerprint)
    return PretrainPlan(spec, Path(data), dict(encoder_options), cfg, options, loader_options, data_config,
                        fingerprint, ident, source)


def _run_config(cfg: LoopConfig, scheme: PretrainScheme, data_config: Mapping[str, Any] | None,
                device: torch.device | None = None) -> dict[str, Any]:
    """The checkpoint's ``config``: loop options, the scheme's sampling and flip rule, data settings
    (not ``snapshot_every``: keeping snapshots changes no weight, so it must not change the checkpoint's id)."""
    loop = {k: v for k, v in cfg.as_dict().items() if k not in IDENTITY_FREE_LOOP_OPTIONS}
    config = {**loop, "sampling": scheme.sampling, "hflip": scheme.hflip, **(data_config or {})}
    if device is not None:
        config["device"] = str(device)
    return config


def run_plan(
    plan: PretrainPlan, out: str | Path, resume: bool = True, *, console: Console | None = None,
    progress: bool = True, on_step: StepCallback | None = None, on_state: StateCallback | None = None,
) -> Path:
    """Train ``plan`` into ``out`` with the data loader of :mod:`offenc_bench.data` (see :func:`pretrain`).

    The loader is made only if steps remain; a resumed run gets a loader seeded by :func:`loader_seed`.
    The checkpoint's lock (:func:`offenc_bench.locking.exclusive`) is held meanwhile, so a second process
    asking for the same checkpoint (a shard, a Ray task) waits, then finds it trained and returns.
    """
    from offenc_bench.data import make_loader

    scheme = scheme_of(plan.spec)

    def batches(start: int) -> Iterator[Mapping[str, Any]]:
        seed = loader_seed(plan.config.seed, start)
        return iter(make_loader(plan.source, scheme.sampling, seed=seed, **plan.loader_options))

    say = (console or log_console()).print
    with exclusive(Path(out), f"checkpoint {out}", lambda line: say(line, highlight=False)) as waited:
        if waited and resume and Path(out).exists():
            say(f"checkpoint {out}: trained by that process meanwhile; using it", highlight=False)
        return pretrain(plan.spec, plan.encoder_options, plan.scheme_options, plan.config, batches, out,
                        resume, data_fingerprint=plan.fingerprint, data_config=plan.data_config,
                        console=console, progress=progress, on_step=on_step, on_state=on_state)


def pretrain_from_data(
    spec: EncoderSpec,
    data: str | Path,
    encoder_options: Mapping[str, Any],
    settings: Mapping[str, Any],
    out: str | Path,
    *,
    resume: bool = True,
    device: str | None = None,
    console: Console | None = None,
    progress: bool = True,
) -> Path:
    """Pretrain ``spec`` on the videos in ``data`` into ``out``: :func:`plan_pretraining` + :func:`run_plan`.

    ``settings`` is a flat mapping of loop options (:data:`LOOP_FIELDS`) and scheme options, as in a
    suite's ``pretrain:`` block; ``device`` overrides the ``device`` loop option.
    """
    plan = plan_pretraining(spec, data, encoder_options, settings, device)
    return run_plan(plan, out, resume, console=console, progress=progress)
