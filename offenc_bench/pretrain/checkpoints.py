"""Encoder checkpoints written by the pretraining loop: the format, atomic writes, and checked loading.

An **encoder checkpoint** (version 1) is one ``torch.save`` file holding only tensors, strings, numbers,
booleans, ``None``, lists and dicts, so it loads with ``torch.load(..., weights_only=True)`` (no pickled
code runs)::

    {
      "format": "offenc-bench-encoder",     # FORMAT
      "version": 1,                          # VERSION; a newer file is refused with a clear message
      "scheme": "moco",                      # the encoder plugin (= pretraining scheme) that wrote it
      "encoder_options": {...},              # the resolved build options (width, norm, proj_dim, ...)
      "scheme_options": {...},               # the resolved scheme options (temperature, queue_size, ...)
      "config": {...},                       # the loop and data configuration (steps, lr, image_size, ...)
      "data_fingerprint": "...",             # the data source's fingerprint ("" when trained on an iterator)
      "step": 1000,                          # optimizer steps taken
      "state_dict": {...},                   # the RL-facing encoder's state dict (CPU tensors)
      "weights_sha256": "...",               # weights_digest(state_dict): what the weights are (checked
                                             # on every read; files written before it have none)
      "summary": {...},                      # optional: loss at start and end, wall time, clips/s
      "offenc_bench_version": "0.1.0",
    }

Only the encoder that a suite freezes is stored here; the objective (EMA target, queue, predictor,
decoder), the optimizer and the RNG states needed to resume live in a sidecar
``<stem>.state.pt`` next to it (see :mod:`offenc_bench.pretrain.loop`), which the loop deletes once the
encoder checkpoint is complete.

A plugin's ``build(checkpoint=PATH, **options)`` loads through :func:`load_pretrained` (or
:func:`load_encoder_checkpoint` for a custom module), which refuses a file of another scheme or of other
backbone options and shows both configurations.

A checkpoint's **identity** (:func:`identity`: scheme, resolved encoder and scheme options, the loop and
data config without execution settings, the data fingerprint) is what a resume must match and what a
suite's checkpoint cache hashes (:func:`identity_key`).
"""

from __future__ import annotations

import hashlib
import re
import warnings
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from offenc_bench.content_key import content_key
from offenc_bench.results.atomic import atomic_open

FORMAT = "offenc-bench-encoder"
VERSION = 1

#: Sidecar suffixes next to an encoder checkpoint ``<stem>.pt``.
STATE_SUFFIX = ".state.pt"
LOSSES_CSV_SUFFIX = ".losses.csv"
LOSSES_PNG_SUFFIX = ".losses.png"

#: The format tag of the resume state sidecar (objective, optimizer, RNG states, step, loss history).
STATE_FORMAT = "offenc-bench-pretrain-state"

#: Config entries that say how or from where a run executes, not what it computes: they are left out of
#: the identity that resume checks and the suite cache hashes (a CPU-trained and a GPU-trained checkpoint
#: of one configuration are the same checkpoint; more workers, or the data folder moved elsewhere, do not
#: retrain: the data is identified by its fingerprint).
EXECUTION_FIELDS = ("device", "precision", "num_workers", "checkpoint_every", "data")

#: The keys every version-1 encoder checkpoint has.
REQUIRED_KEYS = ("format", "version", "scheme", "encoder_options", "scheme_options", "config",
                 "data_fingerprint", "step", "state_dict")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: unreadable, not ours, or from another scheme or configuration."""


class DamagedCheckpointError(CheckpointError):
    """A checkpoint whose weights no longer match the digest it was written with."""


def sidecar(checkpoint: Path, suffix: str) -> Path:
    """``runs/moco.pt`` -> ``runs/moco<suffix>`` (the loss curves and resume state live next to it)."""
    checkpoint = Path(checkpoint)
    stem = checkpoint.stem if checkpoint.suffix else checkpoint.name
    return checkpoint.with_name(stem + suffix)


def save_atomic(obj: Any, path: Path) -> None:
    """``torch.save`` to ``path`` so readers see the old file or the whole new one, never a torn one."""
    with atomic_open(path, "wb") as handle:
        torch.save(obj, handle)


#: What a checkpoint may hold (``torch.load(weights_only=True)``'s allowed set): a file with anything else
#: is refused, never loaded another way, since unpickling arbitrary objects runs arbitrary code.
ALLOWED = "tensors, numbers, strings, booleans, None, lists, tuples and dicts"


def _refusal(path: Path, what: str, err: Exception) -> str:
    """Why torch refused ``path``, in our words: torch's own text advises ``weights_only=False``, the
    unsafe load this project exists to avoid, so it is never relayed."""
    text = str(err)
    found = re.search(r"GLOBAL ([\w.]+)", text)
    if found:
        return (f"{path}: the {what} contains objects outside the allowed set ({found[1]}); offenc-bench "
                f"loads only {ALLOWED}, so it was not written by offenc-bench. Point to a file that "
                f"`offenc-bench pretrain` wrote")
    return (f"{path}: not a readable torch {what} (the file is damaged, truncated or of another format: "
            f"{type(err).__name__}); point to a file that `offenc-bench pretrain` wrote")


def load_weights_only(path: Path, what: str = "checkpoint", mmap: bool = False) -> Any:
    """``torch.load(path, map_location="cpu", weights_only=True)`` with errors that name the file and say,
    in our words, what is wrong (:class:`CheckpointError`): not a torch file, damaged, or holding objects
    outside :data:`ALLOWED`."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: {what} file not found")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; a raw pickle is refused unread
        raise CheckpointError(f"{path}: not a torch {what} (torch.save writes a zip archive; this file is "
                              "not one); point to a file that `offenc-bench pretrain` wrote")
    try:
        with warnings.catch_warnings():  # torch's pickle-protocol notes are not the user's business
            warnings.simplefilter("ignore")
            return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as err:  # torch raises several types for corrupt or foreign files
        raise CheckpointError(_refusal(path, what, err)) from None


def encoder_checkpoint(
    *,
    scheme: str,
    encoder_options: Mapping[str, Any],
    scheme_options: Mapping[str, Any],
    config: Mapping[str, Any],
    data_fingerprint: str,
    step: int,
    state_dict: Mapping[str, torch.Tensor],
    summary: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The version-1 checkpoint dict (see the module docstring); tensors are copied to the CPU."""
    from offenc_bench import __version__

    weights = {k: v.detach().to("cpu", copy=True) for k, v in state_dict.items()}
    return {
        "format": FORMAT,
        "version": VERSION,
        "scheme": scheme,
        "encoder_options": dict(encoder_options),
        "scheme_options": dict(scheme_options),
        "config": dict(config),
        "data_fingerprint": data_fingerprint,
        "step": int(step),
        "state_dict": weights,
        "weights_sha256": weights_digest(weights),
        "summary": dict(summary or {}),
        "offenc_bench_version": __version__,
    }


def read_encoder_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load and check the format of an encoder checkpoint; returns the whole dict (see the module doc)."""
    path = Path(path)
    data = load_weights_only(path, "encoder checkpoint")
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise CheckpointError(
            f"{path}: not an offenc-bench encoder checkpoint (format {found!r}, expected {FORMAT!r}); "
            "write one with `offenc-bench pretrain`"
        )
    version = data.get("version")
    if not isinstance(version, int) or version > VERSION:
        raise CheckpointError(
            f"{path}: encoder checkpoint version {version!r} is newer than this offenc-bench reads "
            f"(version {VERSION}); upgrade offenc-bench"
        )
    missing = [key for key in REQUIRED_KEYS if key not in data]
    if missing:
        raise CheckpointError(f"{path}: encoder checkpoint lacks {', '.join(missing)}; the file is damaged")
    recorded = data.get("weights_sha256")
    if recorded is not None and (not isinstance(data["state_dict"], Mapping)
                                 or weights_digest(data["state_dict"]) != recorded):
        raise DamagedCheckpointError(
            f"{path}: the weights do not match the SHA-256 the checkpoint records ({str(recorded)[:16]}...): "
            "the file is damaged; delete it (a suite's run pretrains it again)")
    return data


def weights_digest(state_dict: Mapping[str, Any]) -> str:
    """The SHA-256 of a state dict's weights: each tensor's name, dtype, shape and bytes, in name order.
    It names the weights themselves, where a checkpoint's id names the recipe that made them."""
    digest = hashlib.sha256()
    for name in sorted(state_dict):
        tensor = state_dict[name]
        if not isinstance(tensor, torch.Tensor):
            raise CheckpointError(f"state_dict entry {name!r} is a {type(tensor).__name__}, not a tensor")
        tensor = tensor.detach().to("cpu").contiguous()
        digest.update(f"{name}\n{tensor.dtype}\n{tuple(tensor.shape)}\n".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
    return digest.hexdigest()


def metadata(checkpoint: Mapping[str, Any]) -> dict[str, Any]:
    """Everything of a checkpoint dict except the weights."""
    return {k: v for k, v in checkpoint.items() if k != "state_dict"}


def _show(options: Mapping[str, Any]) -> str:
    return "{" + ", ".join(f"{k}: {options[k]!r}" for k in sorted(options)) + "}"


def check_compatible(
    path: Path, checkpoint: Mapping[str, Any], scheme: str, options: Mapping[str, Any]
) -> None:
    """Raise :class:`CheckpointError` unless ``checkpoint`` is of ``scheme`` and agrees with ``options``.

    Every key of ``options`` that the checkpoint records must have the recorded value (keys it does not
    record, such as a ``preset`` name, cannot be compared here; pass resolved options to compare all).
    """
    saved = checkpoint["encoder_options"]
    if checkpoint["scheme"] != scheme:
        raise CheckpointError(
            f"{path}: this checkpoint was trained by scheme {checkpoint['scheme']!r} with encoder options "
            f"{_show(saved)} and scheme options {_show(checkpoint['scheme_options'])}, but encoder {scheme!r} "
            f"was asked to load it with options {_show(options)}; name encoder {checkpoint['scheme']!r} "
            f"for this file, or pretrain a {scheme!r} checkpoint (offenc-bench pretrain --scheme {scheme})"
        )
    differing = [k for k in sorted(options) if k in saved and saved[k] != options[k]]
    if differing:
        diffs = ", ".join(f"{k}: {saved[k]!r} in the checkpoint, {options[k]!r} requested" for k in differing)
        raise CheckpointError(
            f"{path}: the {scheme!r} checkpoint was trained with encoder options {_show(saved)}, but the "
            f"encoder was asked for {_show(options)} ({diffs}); drop those options to use the checkpoint's, "
            "or pretrain a checkpoint with them"
        )


def load_encoder_checkpoint(
    path: str | Path, scheme: str, options: Mapping[str, Any]
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The weights and metadata of a ``scheme`` checkpoint whose options agree with ``options``.

    Args:
        path: the encoder checkpoint file.
        scheme: the encoder plugin name asking (``"moco"``); a file of another scheme is refused.
        options: the encoder options the caller builds with; each one the checkpoint records must have
            the recorded value (a ``width`` 8 file cannot load into a ``width`` 16 module).

    Returns:
        ``(state_dict, meta)`` where ``meta`` is the checkpoint without its weights.

    Raises:
        CheckpointError: naming the file and showing both configurations.
    """
    path = Path(path)
    checkpoint = read_encoder_checkpoint(path)
    check_compatible(path, checkpoint, scheme, options)
    return checkpoint["state_dict"], metadata(checkpoint)


def load_pretrained(
    path: str | Path | None,
    scheme: str,
    options: Mapping[str, Any],
    build: Callable[[Mapping[str, Any], Mapping[str, Any]], nn.Module],
) -> nn.Module:
    """Build a module for a checkpoint and load its weights: the whole ``build(checkpoint=...)`` body.

    With ``path`` None there is no checkpoint: the untrained module ``build(options, {})``.

    Options the caller does not give default to the checkpoint's: ``build(options, saved)`` gets the
    caller's options and the checkpoint's resolved options to use as defaults *below* presets and the
    caller's options (``build_resnet3d(options, {**DEFAULTS, **saved})`` does exactly that). The built
    module's ``options`` (when it has that attribute) must then equal the checkpoint's, else the file is
    refused with both configurations.
    """
    if path is None:
        return build(dict(options), {})
    path = Path(path)
    checkpoint = read_encoder_checkpoint(path)
    check_compatible(path, checkpoint, scheme, {k: v for k, v in options.items() if k != "preset"})
    module = build(dict(options), dict(checkpoint["encoder_options"]))
    resolved = getattr(module, "options", None)
    if isinstance(resolved, Mapping):
        check_compatible(path, checkpoint, scheme, resolved)
    try:
        module.load_state_dict(checkpoint["state_dict"])
    except RuntimeError as err:
        raise CheckpointError(
            f"{path}: the {scheme!r} checkpoint's weights do not fit the module built with options "
            f"{_show(dict(resolved or options))}: {err}"
        ) from None
    return module


def file_digest(path: str | Path, length: int = 16) -> str:
    """The first ``length`` hex digits of the file's SHA-256 (identifies a checkpoint by content)."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:length]


# ---------------------------------------------------------------------- identity and resume state
def identity(
    scheme: str,
    encoder_options: Mapping[str, Any],
    scheme_options: Mapping[str, Any],
    config: Mapping[str, Any],
    data_fingerprint: str,
) -> dict[str, Any]:
    """What determines a checkpoint's weights: compared on resume and hashed by the suite cache."""
    return {
        "version": VERSION,
        "scheme": scheme,
        "encoder_options": dict(encoder_options),
        "scheme_options": dict(scheme_options),
        "config": {k: v for k, v in config.items() if k not in EXECUTION_FIELDS},
        "data_fingerprint": data_fingerprint,
    }


def identity_of(meta: Mapping[str, Any]) -> dict[str, Any]:
    """:func:`identity` of an encoder checkpoint's or resume state's metadata."""
    return identity(meta["scheme"], meta["encoder_options"], meta["scheme_options"], meta["config"],
                    meta["data_fingerprint"])


def identity_key(ident: Mapping[str, Any], length: int = 12) -> str:
    """A short content hash of an identity (the suite's checkpoint cache key)."""
    return content_key(ident, length)


def _differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        out = []
        for key in sorted(set(old) | set(new), key=str):
            where = f"{prefix}.{key}" if prefix else str(key)
            out += _differences(old.get(key, "<absent>"), new.get(key, "<absent>"), where)
        return out
    return [] if old == new else [f"{prefix}: {old!r} there, {new!r} now"]


def require_same(path: Path, old: Mapping[str, Any], new: Mapping[str, Any], what: str) -> None:
    """Raise :class:`CheckpointError` listing every difference unless identities ``old`` and ``new`` agree."""
    diffs = _differences(old, new)
    if diffs:
        raise CheckpointError(
            f"{path}: this {what} was written by another configuration ({'; '.join(diffs)}); "
            "choose another output path, or start over (resume=False, `offenc-bench pretrain --restart`)"
        )


def read_state(path: Path) -> dict[str, Any]:
    """Load a pretraining resume state (``<stem>.state.pt``), checking its format."""
    restart = "; rerun with `offenc-bench pretrain --restart` to start over (it replaces this file)"
    try:
        state = load_weights_only(path, "pretraining resume state")
    except CheckpointError as err:
        raise CheckpointError(f"{err}{restart}") from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise CheckpointError(f"{path}: not an offenc-bench pretraining resume state (format "
                              f"{STATE_FORMAT!r}){restart}")
    return state


def resume_step(out: str | Path) -> int:
    """The step a run writing ``out`` would resume from (0 without a resume state)."""
    path = sidecar(Path(out), STATE_SUFFIX)
    if not path.exists():
        return 0
    return int(read_state(path)["step"])


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (the PNG of the loss curves)."""
    with atomic_open(path, "wb") as handle:
        handle.write(data)
