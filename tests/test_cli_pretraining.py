"""The pretraining commands chained as a user would: make-videos -> pretrain -> export-onnx -> onnx plugin."""

from __future__ import annotations

import torch

from offenc_bench.cli import main
from offenc_bench.plugins import get_registry


def test_make_videos_pretrain_export_onnx_chain(tmp_path, capsys):
    corpus, ckpt, onnx_file = tmp_path / "corpus", tmp_path / "byol.pt", tmp_path / "byol.onnx"
    assert main(["make-videos", "--out", str(corpus), "--hours", "0.005", "--image-size", "32"]) == 0
    assert (corpus / "corpus.json").is_file() and list((corpus / "videos").glob("*.mp4"))
    assert main(["pretrain", "--scheme", "byol", "--data", str(corpus), "--out", str(ckpt), "--steps", "3",
                 "--set", "width=8", "--set", "image_size=32", "--set", "batch_size=4",
                 "--set", "num_workers=0"]) == 0
    assert main(["export-onnx", str(ckpt), "--out", str(onnx_file)]) == 0
    assert "max |onnxruntime - torch|" in capsys.readouterr().out
    encoder = get_registry().get("encoder", "onnx").build(path=str(onnx_file))
    taps = encoder(torch.rand(10, 3, 4, 32, 32))
    assert taps["fmap"].shape[0] == 10 and taps["proj"].shape[0] == 10


def test_export_onnx_rejects_a_file_that_is_not_a_checkpoint(tmp_path, capsys):
    bogus = tmp_path / "bogus.pt"
    torch.save({"weights": torch.zeros(1)}, bogus)
    assert main(["export-onnx", str(bogus), "--out", str(tmp_path / "x.onnx")]) == 2
    assert "not an offenc-bench encoder checkpoint" in capsys.readouterr().err
