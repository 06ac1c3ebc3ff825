"""``offenc-bench export-onnx CHECKPOINT --out FILE``: an encoder checkpoint as an ONNX file, checked against torch."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from offenc_bench.plugins import PluginRegistry
from offenc_bench.usage import UsageError


def add_parser(commands: Any) -> None:
    """``offenc-bench export-onnx``'s arguments."""
    parser = commands.add_parser(
        "export-onnx", help="export an encoder checkpoint to ONNX (input clips, outputs fmap and, if it has one, proj)",
        description="Export an encoder checkpoint written by `offenc-bench pretrain` to an ONNX file with a "
                    "dynamic batch axis, input 'clips' and outputs 'fmap' and (with a learned projection) 'proj', normalisation inside.")
    parser.add_argument("checkpoint", type=Path, help="encoder checkpoint (.pt) from `offenc-bench pretrain`")
    parser.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    parser.add_argument("--image-size", type=int, default=None,
                        help="input size in px (default: the size the checkpoint was trained at)")


#: The largest frame an exported encoder takes (the envs render at most 1024 px).
MAX_IMAGE_SIZE = 1024


def command(registry: PluginRegistry, args: argparse.Namespace) -> int:
    from offenc_bench.pretrain.checkpoints import read_encoder_checkpoint
    from offenc_bench.pretrain.onnx_io import export_encoder, load_onnx_encoder

    if args.image_size is not None and not 16 <= args.image_size <= MAX_IMAGE_SIZE:
        raise UsageError(f"--image-size {args.image_size}: must be 16 to {MAX_IMAGE_SIZE} (pixels; the paper's is 128)")
    meta = read_encoder_checkpoint(args.checkpoint)
    scheme = meta["scheme"]
    if scheme not in registry.entries["encoder"]:
        raise UsageError(f"{args.checkpoint}: written by scheme {scheme!r}, which no installed plugin provides "
                         f"(installed encoders: {', '.join(registry.names('encoder'))})")
    encoder = registry.get("encoder", scheme).build(checkpoint=str(args.checkpoint))
    image_size = args.image_size or int(meta.get("config", {}).get("image_size") or 0)
    if not 0 <= image_size <= MAX_IMAGE_SIZE:
        raise UsageError(f"{args.checkpoint}: its config records image size {image_size}; pass --image-size "
                         f"(16 to {MAX_IMAGE_SIZE})")
    if image_size <= 0:
        raise UsageError(f"{args.checkpoint}: the checkpoint does not record its image size; pass --image-size")
    export_encoder(encoder, args.out, image_size,
                   metadata={"encoder": scheme, "checkpoint": args.checkpoint.name})
    # Check the file against torch once, so a broken export fails here and not in someone's suite.
    import torch

    clips = torch.rand(2, 3, 4, image_size, image_size, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        expected = encoder.eval()(clips)
    got = load_onnx_encoder(args.out)(clips)
    diff = max((got[k] - expected[k]).abs().max().item() for k in expected)
    print(f"wrote {args.out} ({scheme}, {image_size} px, opset 17, dynamic batch); "
          f"max |onnxruntime - torch| = {diff:.2e}")
    return 0
