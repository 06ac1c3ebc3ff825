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
it must yield what the uninterrupted one would have from that step on (:func:`~offenc_bench.pretrain.plan.pretrain_from_data`
reseeds the data loader from the step instead, so no clip is replayed). A state or checkpoint written by
another configuration is refused, never mixed in.

:data:`offenc_bench.pretrain.config.LOOP_FIELDS` documents every loop and data option with its default; the
loop's settings, its progress (history.py), momentum copies (ema.py) and planning (plan.py) are modules beside it.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from torch import nn

from offenc_bench.contracts import EncoderSpec
from offenc_bench.pretrain.checkpoints import (
    LOSSES_CSV_SUFFIX,
    LOSSES_PNG_SUFFIX,
    STATE_FORMAT,
    STATE_SUFFIX,
    VERSION,
    encoder_checkpoint,
    identity,
    identity_of,
    metadata,
    read_encoder_checkpoint,
    read_state,
    require_same,
    save_atomic,
    sidecar,
)
from offenc_bench.pretrain.config import (
    LoopConfig,
    OptionError,
    resolve_scheme_options,
    run_config,
    scheme_of,
)
from offenc_bench.pretrain.history import History, ProgressBar, StepCallback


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


Batches = Iterator[Mapping[str, Any]] | Callable[[int], Iterator[Mapping[str, Any]]]




#: Called as ``on_state(path, step)`` after each resume state is written (the Ray executor's driver mode
#: ships it to the driver, so a retry on another node resumes from it).
StateCallback = Callable[[Path, int], None]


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
    config = run_config(cfg, scheme, data_config, device)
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
    with ProgressBar(f"pretrain {spec.name}", cfg.steps, start, console, progress, on_step) as bar:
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


def loader_seed(seed: int, start: int) -> int:
    """The data loader's seed for a run (re)started at step ``start``: the run's seed from step 0, else a
    stream of its own, so a resumed run does not replay the clips it has already trained on."""
    return seed if start == 0 else (seed * 1_000_003 + start) % 2**31
