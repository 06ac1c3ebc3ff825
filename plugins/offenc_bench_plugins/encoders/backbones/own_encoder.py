"""Bring your own (YOLOPv2-style) encoder as a TorchScript file, checked against the encoder contract.

Two layouts (``layout`` option of the ``yolopv2`` plugin's ``build(torchscript=PATH, ...)``):

* ``"clip"``: the scripted module takes ``clips`` float32 ``(B, 3, T, H, W)`` in [0, 1] and returns a
  dict ``{"fmap": (B, C, T', H', W'), "proj": (B, D)}`` or a tuple ``(fmap, proj)``: the full contract;
  a module without a learned projection returns ``{"fmap": ...}`` alone (or just the tensor).
* ``"frame"``: the scripted module is a 2-D single-frame backbone, images ``(N, 3, H, W)`` in [0, 1] ->
  a feature map ``(N, C, H', W')`` (a tensor, or a dict/tuple whose first entry or ``"fmap"`` is it). It
  is applied to every frame (the B*T frames in one batch) and the maps are stacked over time:
  ``fmap (B, C, T, H', W')``, and no ``proj`` (a pooling of ``fmap`` is not a learned projection, so the
  ``pro1d`` heads are refused on it; see :mod:`offenc_bench.run.taps`).

Normalisation (mean/std) is the scripted module's business, as for every encoder. Outputs are checked on
every call (cheap: type, keys, rank, batch size, dtype) and once at load with a zero clip of
``probe_size`` pixels, so a module that breaks the contract fails at build time with a message that
says what the contract expects.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from offenc_bench.plugin_utils import check_value, choice_option

LAYOUTS = ("clip", "frame")

CLIP_CONTRACT = (
    "a 'clip' encoder must map clips float32 (B, 3, T, H, W) to a dict {'fmap': (B, C, T', H', W'), "
    "'proj': (B, D)} or a tuple (fmap, proj) of float tensors ('proj' only with a learned projection: "
    "{'fmap': ...} or the fmap tensor alone otherwise)"
)
FRAME_CONTRACT = (
    "a 'frame' encoder must map images float32 (N, 3, H, W) to a float feature map (N, C, H', W') "
    "(a tensor, or a dict with 'fmap', or a tuple whose first entry is the map)"
)


class ContractError(ValueError):
    """A user's encoder module returned something the encoder contract does not allow."""


def _describe(value: Any) -> str:
    if isinstance(value, torch.Tensor):
        return f"a {value.dtype} tensor of shape {tuple(value.shape)}"
    if isinstance(value, Mapping):
        return f"a dict with keys {sorted(map(str, value))}"
    if isinstance(value, tuple | list):
        return f"a {type(value).__name__} of {len(value)} items"
    return f"a {type(value).__name__}"


def _check_tensor(name: str, value: Any, rank: int, batch: int, contract: str) -> torch.Tensor:
    if not isinstance(value, torch.Tensor) or value.dim() != rank or not value.is_floating_point():
        raise ContractError(
            f"{name} must be a float tensor of rank {rank}, got {_describe(value)}; {contract}"
        )
    if value.shape[0] != batch:
        raise ContractError(f"{name} has batch size {value.shape[0]}, expected {batch}; {contract}")
    return value


def clip_taps(output: Any, batch: int) -> dict[str, torch.Tensor]:
    """Check a 'clip' module's output and return it as ``{"fmap"[, "proj"]}``."""
    if isinstance(output, Mapping):
        if "fmap" not in output:
            raise ContractError(
                f"the encoder's output lacks ['fmap'] (got {_describe(output)}); {CLIP_CONTRACT}"
            )
        fmap, proj = output["fmap"], output.get("proj")
    elif isinstance(output, tuple | list) and len(output) == 2:
        fmap, proj = output
    elif isinstance(output, torch.Tensor):
        fmap, proj = output, None
    else:
        raise ContractError(f"the encoder returned {_describe(output)}; {CLIP_CONTRACT}")
    taps = {"fmap": _check_tensor("fmap", fmap, 5, batch, CLIP_CONTRACT)}
    if proj is not None:
        taps["proj"] = _check_tensor("proj", proj, 2, batch, CLIP_CONTRACT)
    return taps


def frame_map(output: Any, batch: int) -> torch.Tensor:
    """Check a 'frame' module's output and return its feature map ``(N, C, H', W')``."""
    if isinstance(output, Mapping):
        if "fmap" not in output:
            raise ContractError(
                f"the frame encoder returned {_describe(output)} without 'fmap'; {FRAME_CONTRACT}"
            )
        output = output["fmap"]
    elif isinstance(output, tuple | list) and output:
        output = output[0]
    return _check_tensor("the frame feature map", output, 4, batch, FRAME_CONTRACT)


class ClipEncoder(nn.Module):
    """A user's clip-level module, its outputs checked against the contract on every call."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, clips: torch.Tensor) -> dict[str, torch.Tensor]:
        return clip_taps(self.module(clips), clips.shape[0])


class FrameEncoder(nn.Module):
    """A user's 2-D single-frame backbone applied to every frame; maps stacked over time (oldest first)."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, clips: torch.Tensor) -> dict[str, torch.Tensor]:
        if clips.dim() != 5 or clips.shape[1] != 3:
            raise ValueError(f"expected clips (B, 3, T, H, W), got shape {tuple(clips.shape)}")
        b, _, t, h, w = clips.shape
        frames = clips.transpose(1, 2).reshape(b * t, 3, h, w)
        maps = frame_map(self.module(frames), b * t)
        return {"fmap": maps.view(b, t, *maps.shape[1:]).transpose(1, 2)}  # (B, C, T, H', W')


def load_torchscript(path: str | Path, layout: str = "clip", probe_size: int | None = 64) -> nn.Module:
    """Load a TorchScript file as an encoder of ``layout`` and probe it once with a zero clip.

    Raises:
        FileNotFoundError: no such file.
        ValueError: an unknown ``layout``, or a file that is not TorchScript.
        ContractError: the module's outputs break the contract (the message says what it expects).
    """
    check_value("yolopv2", "layout", choice_option("clip", LAYOUTS), layout)
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"yolopv2 option 'torchscript': no such file {str(path)!r}")
    try:
        with warnings.catch_warnings():
            # Recent torch marks torch.jit deprecated; loading a user's existing file is what they asked for.
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(str(path), map_location="cpu")
    except RuntimeError as err:
        raise ValueError(
            f"yolopv2 option 'torchscript': {str(path)!r} is not a TorchScript file "
            f"(save one with torch.jit.script(model).save(path)): {err}"
        ) from err
    encoder = ClipEncoder(module) if layout == "clip" else FrameEncoder(module)
    if probe_size is not None:
        was_training = encoder.training
        encoder.eval()
        try:
            with torch.no_grad():
                encoder(torch.zeros(1, 3, 4, probe_size, probe_size))
        except ContractError:
            raise
        except RuntimeError as err:
            contract = CLIP_CONTRACT if layout == "clip" else FRAME_CONTRACT
            other = "frame" if layout == "clip" else "clip"
            kind = "a single-frame 2-D backbone" if layout == "clip" else "a clip-level (3-D) module"
            reason = str(err).strip().splitlines()[-1]  # TorchScript prefixes pages of its own traceback
            raise ContractError(
                f"{str(path)!r} failed on a zero clip (1, 3, 4, {probe_size}, {probe_size}) with layout "
                f"{layout!r}: {reason}; {contract}. If it is {kind}, set layout: {other}; if it needs "
                "another input size, set probe_size"
            ) from err
        finally:
            encoder.train(was_training)
    return encoder
