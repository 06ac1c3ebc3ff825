"""The ``dpc`` encoder plugin: shapes, the dense InfoNCE against a hand computation, learning on
predictable motion through the shared pretraining loop, and checkpoint loading (width 8, 32 px)."""

from __future__ import annotations

import csv
import math

import pytest
import torch
from offenc_bench_plugins.encoders import dpc
from offenc_bench_plugins.encoders.backbones.convgru import ConvGRU
from offenc_bench_plugins.encoders.backbones.resnet3d import feature_shapes

from offenc_bench.plugins import build_registry
from offenc_bench.pretrain.checkpoints import CheckpointError
from offenc_bench.pretrain.loop import pretrain
from offenc_bench.run.taps import check_taps

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def moving_squares(generator: torch.Generator, batch: int, blocks: int, size: int = 32) -> torch.Tensor:
    """Sequences ``(B, N, 3, 4, H, W)`` of one coloured square moving at a constant velocity (wrapping
    around the borders): the future blocks follow from the past ones."""
    frames = blocks * 4
    t = torch.arange(frames, dtype=torch.float32).view(1, frames, 1, 1)
    colour = torch.rand(batch, 1, 3, 1, 1, generator=generator) * 0.8 + 0.2
    side = torch.randint(6, 11, (batch, 1, 1, 1), generator=generator).float()
    start = torch.rand(batch, 2, 1, 1, 1, generator=generator) * size
    velocity = torch.rand(batch, 2, 1, 1, 1, generator=generator) * 3 - 1.5
    y, x = start[:, 0] + velocity[:, 0] * t, start[:, 1] + velocity[:, 1] * t  # (B, frames, 1, 1)
    grid = torch.arange(size, dtype=torch.float32)
    inside = ((grid.view(1, 1, -1, 1) - y) % size < side) & ((grid.view(1, 1, 1, -1) - x) % size < side)
    video = colour * inside.unsqueeze(2).float()  # (B, frames, 3, H, W)
    return video.view(batch, blocks, 4, 3, size, size).permute(0, 1, 3, 2, 4, 5).contiguous()


def test_registered_with_a_sequence_scheme():
    spec = build_registry().get("encoder", "dpc")
    assert spec.pretrain is not None and spec.pretrain.sampling == "sequence"
    assert spec.pretrain.defaults == dpc.SCHEME_DEFAULTS
    assert not spec.trainable


@pytest.mark.parametrize(("size", "kernel", "cells"), [(32, 1, 2), (48, 3, 3)])
def test_output_shapes(size, kernel, cells):
    encoder = dpc.build(width=8, gru_kernel=kernel)
    objective = dpc.build_objective(encoder, {"blocks": 4, "pred_steps": 2})
    blocks = torch.rand(2, 4, 3, 4, size, size)
    out = objective.predict(blocks)
    assert out.features.shape == (2, 4, 64, cells, cells)
    assert out.context.shape == (2, 64, cells, cells)
    assert out.predictions.shape == (2, 2, 64, cells, cells)
    loss, score = dpc.dense_infonce(out.predictions, out.features[:, -2:], 0.1, True)
    positions = 2 * 2 * cells * cells
    assert score.shape == (positions, positions)
    assert loss.dim() == 0 and torch.isfinite(loss)
    # Context is a GRU state: bounded by tanh.
    assert out.context.abs().max() <= 1


def test_rl_encoder_follows_the_contract():
    encoder = dpc.build(width=8).eval()
    with torch.no_grad():
        taps = encoder(torch.rand(3, 3, 4, 32, 32))
    assert taps["fmap"].shape == (3, 64, 1, 2, 2)
    # DPC trains no projection: no proj tap (a pooled fmap would make pro1d a copy of avg1d)
    assert set(taps) == {"fmap"}
    check_taps(taps, batch=3)
    assert feature_shapes(dpc.build(width=8, taps="context"), 32) == {"fmap": (64, 1, 2, 2)}
    assert "taps" not in encoder.options and encoder.options["gru_kernel"] == 1
    assert "proj_dim" not in encoder.options


def test_paper_preset_gives_the_papers_dpc_shape():
    with torch.device("meta"):  # shapes only: no 33M-parameter init, no 14-GMAC forward
        encoder = dpc.build(preset="paper", seed=None)
        fmap = encoder(torch.empty(1, 3, 4, 128, 128))["fmap"]
    assert tuple(fmap.shape[1:]) == (128, 1, 8, 8)  # the paper's (8, 8, 128)
    assert encoder.options["width"] == 64 and encoder.options["out_channels"] == 128


def test_dense_infonce_matches_a_hand_computation():
    generator = torch.Generator().manual_seed(3)
    pred = torch.randn(2, 2, 3, 1, 2, generator=generator)  # B=2, k=2, C=3, H=1, W=2 -> 8 positions
    target = torch.randn(2, 2, 3, 1, 2, generator=generator)
    # Rows are flattened in (item, step, y, x) order.
    queries = [pred[b, t, :, 0, x].tolist() for b in range(2) for t in range(2) for x in range(2)]
    keys = [target[b, t, :, 0, x].tolist() for b in range(2) for t in range(2) for x in range(2)]
    for normalize, temperature in ((False, 1.0), (True, 0.5)):

        def prep(v, normalize=normalize):
            n = math.sqrt(sum(c * c for c in v)) if normalize else 1.0
            return [c / n for c in v]

        q, k = [prep(v) for v in queries], [prep(v) for v in keys]
        logits = [[sum(a * b for a, b in zip(qi, kj, strict=True)) / temperature for kj in k] for qi in q]
        expected = sum(-row[i] + math.log(sum(math.exp(v) for v in row)) for i, row in enumerate(logits)) / 8
        loss, score = dpc.dense_infonce(pred, target, temperature, normalize)
        assert score.shape == (8, 8)
        assert torch.allclose(score, torch.tensor(logits), atol=1e-6)
        assert loss.item() == pytest.approx(expected, abs=1e-6)


def test_convgru_runs_over_a_sequence_and_keeps_the_map_size():
    gru = ConvGRU(4, 6, kernel_size=3)
    sequence = torch.rand(2, 5, 4, 3, 3)
    state = gru(sequence)
    assert state.shape == (2, 6, 3, 3) and state.abs().max() < 1
    # Running it step by step from no state is the same computation.
    manual = None
    for step in range(5):
        manual = gru.step(sequence[:, step], manual)
    assert torch.allclose(manual, state)
    # With 1x1 gates every position keeps its own memory: a change at one cell stays there.
    local = ConvGRU(4, 6, kernel_size=1)
    changed = sequence.clone()
    changed[:, :, :, 0, 0] += 1
    diff = (local(changed) - local(sequence)).abs().sum(dim=(0, 1))
    assert diff[0, 0] > 0 and diff.flatten()[1:].max() == 0
    with pytest.raises(ValueError, match="odd"):
        ConvGRU(4, 6, kernel_size=2)


def test_loss_falls_on_predictable_motion_with_the_shared_loop(tmp_path):
    spec = build_registry().get("encoder", "dpc")
    generator = torch.Generator().manual_seed(0)

    def batches():
        while True:
            yield {"blocks": moving_squares(generator, 8, 4)}

    out = pretrain(
        spec,
        {"width": 8},
        {"blocks": 4, "pred_steps": 2},
        {"steps": 150, "batch_size": 8, "lr": 1e-3, "checkpoint_every": 1000, "image_size": 32},
        batches(),
        tmp_path / "dpc.pt",
        progress=False,
    )
    with open(tmp_path / "dpc.losses.csv") as handle:
        rows = list(csv.DictReader(handle))
    losses = [float(r["loss"]) for r in rows]
    top1 = [float(r["top1"]) for r in rows]
    chance = math.log(8 * 2 * 2 * 2)  # P = B k H' W' = 32 candidates per query
    start, end = sum(losses[:10]) / 10, sum(losses[-20:]) / 20
    assert start > 0.9 * chance
    assert end < 0.6 * start, (start, end)
    assert sum(top1[-20:]) / 20 > 0.15  # chance is 1/32

    # The checkpoint loads into build(checkpoint=...), taps may differ, other schemes and widths are refused.
    encoder = dpc.build(checkpoint=out, taps="context")
    assert encoder.options == {**encoder.options, "width": 8} and encoder.taps == "context"
    saved = torch.load(out, weights_only=True)["state_dict"]
    assert all(torch.equal(value, saved[name]) for name, value in encoder.state_dict().items())
    with pytest.raises(CheckpointError, match="width"):
        dpc.build(checkpoint=out, width=16)
    yolopv2 = build_registry().get("encoder", "yolopv2")
    with pytest.raises(CheckpointError, match="'dpc'"):
        yolopv2.build(checkpoint=out)


def test_bad_options_name_the_field():
    with pytest.raises(ValueError, match="'taps'"):
        dpc.build(width=8, taps="everything")
    with pytest.raises(ValueError, match="'gru_kernel'"):
        dpc.build(width=8, gru_kernel=2)
    with pytest.raises(ValueError, match="'proj_dim'.*out_channels"):
        dpc.build(width=8, proj_dim=32)
    with pytest.raises(ValueError, match="unknown encoder option 'depth'"):
        dpc.build(width=8, depth=3)
    encoder = dpc.build(width=8)
    with pytest.raises(ValueError, match="'blocks'.*'pred_steps'"):
        dpc.build_objective(encoder, {"blocks": 3, "pred_steps": 3})
    with pytest.raises(ValueError, match="unknown dpc option 'horizon'"):
        dpc.build_objective(encoder, {"horizon": 3})
    with pytest.raises(ValueError, match="'temperature'"):
        dpc.build_objective(encoder, {"temperature": 0})
    objective = dpc.build_objective(encoder, {"blocks": 4, "pred_steps": 3})
    with pytest.raises(ValueError, match="3 blocks per sequence.*'blocks'"):
        objective({"blocks": torch.rand(2, 3, 3, 4, 32, 32)})
    with pytest.raises(ValueError, match=r"\(B, N, 3, T, H, W\)"):
        objective({"blocks": torch.rand(2, 3, 4, 32, 32)})
    with pytest.raises(TypeError, match="DPCEncoder"):
        dpc.build_objective(torch.nn.Conv2d(1, 1, 1), {})
