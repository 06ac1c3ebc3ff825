"""ONNX: the exchange format for frozen encoders, so a model from any framework can take part.

The ONNX encoder contract (what :func:`export_encoder` writes and :func:`load_onnx_encoder` accepts):

* one input named ``clips``: float32 ``(batch, 3, T, H, W)``, values in [0, 1], T = 4 frames oldest first;
  the batch axis is dynamic and T is fixed by the file; H and W are either fixed by the file or dynamic
  (a fully convolutional encoder, which then runs at any image size: its output shapes are whatever one
  probe pass at the run's image size gives, like a torch encoder's);
* an output named ``fmap`` (float32, rank 5: ``(batch, C, T', H', W')``) and, for an encoder with a
  learned projection layer, one named ``proj`` (float32, rank 2: ``(batch, D)``); an encoder without one
  has no ``proj`` output (see :mod:`offenc_bench.run.taps`);
* normalisation (mean/std) happens inside the graph, so the file is self-contained.

:func:`export_encoder` uses torch's TorchScript-based exporter (``dynamo=False``): it gives opset 17 and
a dynamic batch axis (measured: docs/benchmarks.md), and dynamic H and W with ``dynamic_spatial=True``.
Files carry ``metadata_props`` saying where they came from.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from offenc_bench.contracts import CLIP_FRAMES, TAP_RANKS

INPUT_NAME = "clips"
OUTPUT_RANKS = TAP_RANKS
REQUIRED_OUTPUTS = ("fmap",)
OPSET = 17
CONTRACT = (
    "an ONNX encoder has one float32 input 'clips' of rank 5 (batch, 3, T, H, W) with T fixed and H, W "
    "fixed or dynamic, a float32 output "
    "'fmap' of rank 5 (batch, C, T', H', W') and, with a learned projection, 'proj' of rank 2 (batch, D)"
)


class OnnxContractError(ValueError):
    """An ONNX file that breaks the encoder contract; the message names the file and the rule."""


class _TupleOutputs(torch.nn.Module):
    """ONNX export wants a tuple, the encoder contract returns a mapping: the taps ``names``, in order."""

    def __init__(self, encoder: torch.nn.Module, names: tuple[str, ...]) -> None:
        super().__init__()
        self.encoder = encoder
        self.names = names

    def forward(self, clips: torch.Tensor) -> tuple[torch.Tensor, ...]:
        taps = self.encoder(clips)
        return tuple(taps[name] for name in self.names)


def export_encoder(
    encoder: torch.nn.Module,
    out: Path,
    image_size: int,
    metadata: Mapping[str, Any] | None = None,
    frames: int = CLIP_FRAMES,
    dynamic_spatial: bool = False,
) -> Path:
    """Export an encoder (eval mode) to ``out`` under the ONNX encoder contract; returns ``out``.

    ``dynamic_spatial``: H and W of the input (and H', W' of ``fmap``) become dynamic axes, for a fully
    convolutional encoder that should run at any image size; otherwise they are fixed at ``image_size``.
    """
    import onnx

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    was_training = encoder.training
    encoder.eval()
    example = torch.rand(2, 3, frames, image_size, image_size, generator=torch.Generator().manual_seed(0))
    tmp = out.with_name(f".{out.name}.tmp")
    with torch.no_grad():
        names = tuple(name for name in OUTPUT_RANKS if name in encoder(example[:1]))
    try:
        # The encoders' input checks are Python conditionals; tracing them as constants is what we want.
        with torch.no_grad(), warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
            torch.onnx.export(
                _TupleOutputs(encoder, names),
                (example,),
                str(tmp),
                input_names=[INPUT_NAME],
                output_names=list(names),
                dynamic_axes=_dynamic_axes(names, dynamic_spatial),
                opset_version=OPSET,
                dynamo=False,
            )
        model = onnx.load(str(tmp))
        for key, value in {"offenc_bench.image_size": image_size, "offenc_bench.frames": frames,
                           **{f"offenc_bench.{k}": v for k, v in (metadata or {}).items()}}.items():
            entry = model.metadata_props.add()
            entry.key, entry.value = key, str(value)
        onnx.save(model, str(tmp))
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
        encoder.train(was_training)
    return out


def _dynamic_axes(taps: tuple[str, ...], spatial: bool) -> dict[str, dict[int, str]]:
    """The batch axis of the input and every tap, and with ``spatial`` the H, W axes of ``clips`` and
    ``fmap`` (``proj`` has none)."""
    axes: dict[str, dict[int, str]] = {name: {0: "batch"} for name in (INPUT_NAME, *taps)}
    if spatial:
        axes[INPUT_NAME].update({3: "height", 4: "width"})
        if "fmap" in axes:
            axes["fmap"].update({3: "fmap_height", 4: "fmap_width"})
    return axes


def _check_contract(path: Path, session: Any) -> tuple[int, int | None, int | None, tuple[str, ...]]:
    """Raise :class:`OnnxContractError` unless the session's graph follows the contract; returns T, H and
    W (None for a dynamic H or W) and the names of the taps it outputs."""
    inputs = session.get_inputs()
    if len(inputs) != 1 or inputs[0].name != INPUT_NAME:
        names = [i.name for i in inputs]
        raise OnnxContractError(f"{path}: inputs are {names}, expected exactly one named {INPUT_NAME!r}; {CONTRACT}")
    clip = inputs[0]
    if clip.type != "tensor(float)" or len(clip.shape) != 5:
        raise OnnxContractError(
            f"{path}: input {INPUT_NAME!r} is {clip.type} of rank {len(clip.shape)}, expected tensor(float) "
            f"of rank 5; {CONTRACT}"
        )
    channels, frames, height, width = clip.shape[1:]
    if channels != 3 or not isinstance(frames, int):
        raise OnnxContractError(
            f"{path}: input {INPUT_NAME!r} has shape {clip.shape}; expected (batch, 3, T, H, W) with a fixed "
            f"T; {CONTRACT}"
        )
    outputs = {o.name: o for o in session.get_outputs()}
    for name, rank in OUTPUT_RANKS.items():
        output = outputs.get(name)
        if output is None:
            if name not in REQUIRED_OUTPUTS:
                continue
            raise OnnxContractError(f"{path}: outputs are {sorted(outputs)}, missing {name!r}; {CONTRACT}")
        if output.type != "tensor(float)" or len(output.shape) != rank:
            raise OnnxContractError(
                f"{path}: output {name!r} is {output.type} of rank {len(output.shape)}, expected "
                f"tensor(float) of rank {rank}; {CONTRACT}"
            )
    # onnxruntime reports a dynamic axis by its name (a str) or as None
    height, width = (d if isinstance(d, int) else None for d in (height, width))
    return frames, height, width, tuple(name for name in OUTPUT_RANKS if name in outputs)


class OnnxRuntimeEncoder(torch.nn.Module):
    """An ONNX encoder file run by onnxruntime behind the torch encoder interface (frozen, CPU tensors).

    ``forward(clips)`` returns the file's taps (``{"fmap"[, "proj"]}``) like any encoder, so the harness and heads cannot
    tell it from a torch module. It has no parameters and cannot be trained.
    """

    backend = "onnxruntime"

    def __init__(self, path: Path, threads: int | None = None) -> None:
        super().__init__()
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"ONNX encoder file {self.path} not found (a relative path is read from "
                                    f"the current folder {Path.cwd()}); fix the encoder's options.path")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads or torch.get_num_threads()
        try:
            self.session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        except Exception as err:  # onnxruntime raises its own exception types for malformed files
            raise OnnxContractError(f"{self.path}: onnxruntime cannot load it ({err}); {CONTRACT}") from None
        self.frames, self.height, self.width, self.taps = _check_contract(self.path, self.session)
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)

    @property
    def dynamic_spatial(self) -> bool:
        """True for a file whose H and W are dynamic axes (it runs at any image size)."""
        return self.height is None and self.width is None

    def forward(self, clips: torch.Tensor) -> dict[str, torch.Tensor]:
        expected = (3, self.frames, self.height, self.width)
        if clips.dim() != 5 or any(e is not None and e != got for e, got in zip(expected, clips.shape[1:])):
            shown = ", ".join("H" if e is None and i == 2 else "W" if e is None else str(e)
                              for i, e in enumerate(expected))
            raise ValueError(f"{self.path.name} expects clips (B, {shown}), got {tuple(clips.shape)}")
        array = np.ascontiguousarray(clips.detach().cpu().numpy(), dtype=np.float32)
        values = self.session.run(list(self.taps), {INPUT_NAME: array})
        return {name: torch.from_numpy(value) for name, value in zip(self.taps, values, strict=True)}


def load_onnx_encoder(path: str | Path, threads: int | None = None) -> OnnxRuntimeEncoder:
    """Open an ONNX encoder file, checking the contract (see the module docstring)."""
    return OnnxRuntimeEncoder(Path(path), threads)
