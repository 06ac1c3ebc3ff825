"""The ``onnx`` encoder: any ONNX file that follows the encoder contract, run by onnxruntime.

This is the bring-your-own-encoder path for models from other frameworks (JAX, TensorFlow, a PyTorch
fork): export your model with one float32 input ``clips`` ``(batch, 3, 4, H, W)`` in [0, 1] and outputs
``fmap`` ``(batch, C, T', H', W')`` and ``proj`` ``(batch, D)``, normalisation inside the graph (the full
contract is in :mod:`offenc_bench.pretrain.onnx_io`). H and W may be fixed (the file then runs only at
that image size) or dynamic axes (a fully convolutional file, which runs at the suite's image size: its
output shapes come from one probe pass at that size). Then name it in a suite::

    encoders:
      - {name: onnx, options: {path: my_encoder.onnx}}

The file is checked when it is loaded; a file that breaks the contract is rejected with a message that
says what the contract expects. The encoder is always frozen.

Options: ``path`` (required), ``threads`` (onnxruntime intra-op threads; default: torch's thread count).
"""

from __future__ import annotations

from typing import Any

from offenc_bench import EncoderSpec, hookimpl
from offenc_bench.plugin_utils import (
    OnnxRuntimeEncoder,
    int_option,
    load_onnx_encoder,
    text_option,
    validate_options,
)

OPTIONS = {"path": text_option(None, nullable=True), "threads": int_option(None, 1, nullable=True)}


def build(**options: Any) -> OnnxRuntimeEncoder:
    """Load the ONNX encoder at ``options["path"]``."""
    resolved = validate_options("onnx", OPTIONS, options)
    if not resolved["path"]:
        raise ValueError("the onnx encoder needs options.path: the .onnx file to run")
    return load_onnx_encoder(resolved["path"], resolved["threads"])


@hookimpl
def register_encoders(register):
    register(
        EncoderSpec(
            name="onnx",
            build=build,
            description="any ONNX file with input 'clips' and outputs 'fmap', 'proj', run by onnxruntime",
        )
    )
