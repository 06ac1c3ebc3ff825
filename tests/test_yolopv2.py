"""The ``yolopv2`` encoder plugin: head shapes, CenterNet targets/decoding, every task learning on rendered
scenes whose labels we know exactly, flip consistency, checkpoints, and the own-encoder TorchScript path."""

from __future__ import annotations

import warnings

import pytest
import torch
from offenc_bench_plugins.encoders import yolopv2
from offenc_bench_plugins.encoders.backbones import centernet
from offenc_bench_plugins.encoders.backbones.multitask_heads import pyramid_features, segmentation_loss
from offenc_bench_plugins.encoders.backbones.own_encoder import ContractError
from offenc_bench_plugins.encoders.backbones.resnet3d import feature_shapes
from torch import nn

from offenc_bench.plugins import build_registry
from offenc_bench.pretrain.checkpoints import CheckpointError
from offenc_bench.pretrain.loop import pretrain
from offenc_bench.run.taps import check_taps

ROAD, LINE, GRASS = (0.45, 0.45, 0.45), (1.0, 1.0, 1.0), (0.15, 0.45, 0.15)
COLOURS = ((0.9, 0.1, 0.1), (0.1, 0.2, 0.9))  # class 0 red, class 1 blue


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def render_scene(
    size: int, road: tuple[int, int, int], boxes: list[tuple[int, int, int, int, int]], noise: torch.Tensor
):
    """One frame and its labels: a grey road (rows >= horizon, columns left..right) with three white lane
    lines, and filled rectangles ``(class, x0, y0, w, h)`` in pixels that occlude road and lines."""
    horizon, left, right = road
    ys, xs = torch.arange(size).view(-1, 1), torch.arange(size).view(1, -1)
    image = torch.tensor(GRASS).view(3, 1, 1) + 0.05 * noise
    drivable = (ys >= horizon) & (xs >= left) & (xs < right)
    lanes = torch.zeros(size, size, dtype=torch.bool)
    for x in (left + 2, (left + right) // 2, right - 4):
        lanes |= (ys >= horizon) & (xs >= x) & (xs < x + 2)
    image = torch.where(drivable, torch.tensor(ROAD).view(3, 1, 1), image)
    image = torch.where(lanes, torch.tensor(LINE).view(3, 1, 1), image)
    rows = []
    for cls, x0, y0, w, h in boxes:
        image[:, y0 : y0 + h, x0 : x0 + w] = torch.tensor(COLOURS[cls]).view(3, 1)[:, :, None]
        drivable[y0 : y0 + h, x0 : x0 + w] = False
        lanes[y0 : y0 + h, x0 : x0 + w] = False
        rows.append([cls, (x0 + w / 2) / size, (y0 + h / 2) / size, w / size, h / size])
    return image, drivable.to(torch.uint8), lanes.to(torch.uint8), rows


def labelled_batch(generator: torch.Generator, batch: int, size: int = 32, max_boxes: int = 3) -> dict:
    """A labelled batch in the scheme's format: static 4-frame clips of random rendered scenes."""

    def randint(low: int, high: int) -> int:
        return int(torch.randint(low, high, (1,), generator=generator))

    images, drivable, lanes = [], [], []
    boxes = torch.full((batch, max_boxes, 5), -1.0)
    for item in range(batch):
        road = (randint(size // 4, size // 2), randint(0, size // 3), randint(2 * size // 3, size))
        rects = []
        for k in range(randint(1, max_boxes + 1)):
            w, h = randint(size // 6, size // 3), randint(size // 6, size // 3)
            rects.append((k % 2, randint(0, size - w), randint(0, size - h), w, h))
        image, d, lane, rows = render_scene(size, road, rects, torch.rand(3, size, size, generator=generator))
        images.append(image), drivable.append(d), lanes.append(lane)
        boxes[item, : len(rows)] = torch.tensor(rows)
    clips = torch.stack(images).unsqueeze(2).expand(-1, -1, 4, -1, -1).contiguous()
    return {"clips": clips, "drivable": torch.stack(drivable), "lanes": torch.stack(lanes), "boxes": boxes}


@pytest.fixture(scope="module")
def trained():
    """A width-8 encoder with a 16-channel neck, trained for 150 Adam steps on rendered 32-px scenes."""
    torch.manual_seed(0)
    generator = torch.Generator().manual_seed(0)
    objective = yolopv2.build_objective(yolopv2.build(width=8), {"neck_channels": 16})
    optimizer = torch.optim.Adam(objective.parameters(), lr=3e-3)
    history = []
    for _ in range(150):
        loss, logged = objective(labelled_batch(generator, 8))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        objective.after_step(len(history))
        history.append(logged)
    return objective.eval(), history


def mean(history: list[dict], key: str, rows: slice) -> float:
    values = [h[key] for h in history[rows]]
    return sum(values) / len(values)


def test_registered_with_a_labelled_scheme():
    spec = build_registry().get("encoder", "yolopv2")
    assert spec.pretrain is not None and spec.pretrain.sampling == "labelled" and spec.pretrain.hflip


@pytest.mark.parametrize(("options", "grid"), [({"width": 8}, 12), ({"width": 8, "maxpool": True}, 6)])
def test_head_shapes(options, grid):
    encoder = yolopv2.build(**options)
    objective = yolopv2.build_objective(encoder, {"num_classes": 3, "neck_channels": 16}).eval()
    clips = torch.rand(2, 3, 4, 48, 48)
    with torch.no_grad():
        out = objective.heads(clips)
        levels, fmap = pyramid_features(encoder, clips)
        taps = encoder(clips)
    assert out["heatmap"].shape == (2, 3, grid, grid)
    assert out["size"].shape == out["offset"].shape == (2, 2, grid, grid)
    assert out["drivable"].shape == out["lanes"].shape == (2, 48, 48)
    # The pyramid walk is the backbone's own forward: its last map is the RL-facing fmap.
    assert torch.allclose(fmap, taps["fmap"]) and len(levels) == 3
    assert set(taps) == {"fmap"}  # the supervised heads train no projection: no proj tap
    check_taps(taps, batch=2)
    assert feature_shapes(encoder, 48)["fmap"] == (64, 1, 3 if grid == 12 else 2, 3 if grid == 12 else 2)


def test_encode_then_decode_returns_the_boxes():
    boxes = torch.tensor([[[0, 0.30, 0.40, 0.25, 0.20], [1, 0.80, 0.70, 0.15, 0.30], [-1, 0, 0, 0, 0]]])
    targets = centernet.encode(boxes, 2, 8, 8)
    assert targets.mask.sum() == 2 and targets.heatmap.max() == 1
    logits = torch.logit(targets.heatmap, eps=1e-6)  # a perfect heatmap
    (found,) = centernet.decode(logits, targets.size, targets.offset, threshold=0.5)
    found = found[found[:, 0].argsort()]
    assert torch.allclose(found[:, [0, 2, 3, 4, 5]], boxes[0, :2], atol=1e-5)


def test_focal_loss_matches_a_hand_computation():
    logits = torch.tensor([[[[2.0, -1.0]]]])
    target = torch.tensor([[[[1.0, 0.5]]]])
    p = torch.sigmoid(logits).flatten().tolist()
    positive = -((1 - p[0]) ** 2) * torch.log(torch.tensor(p[0]))
    negative = -((1 - 0.5) ** 4) * p[1] ** 2 * torch.log(torch.tensor(1 - p[1]))
    assert centernet.focal_loss(logits, target).item() == pytest.approx(
        (positive + negative).item(), rel=1e-5
    )


def test_flip_consistency_of_targets_and_losses():
    generator = torch.Generator().manual_seed(5)
    # Random (not pixel-aligned) centres: a centre exactly on a cell border has no mirror cell.
    boxes = torch.cat(
        [
            torch.randint(0, 2, (4, 3, 1), generator=generator).float(),
            0.1 + 0.8 * torch.rand(4, 3, 4, generator=generator) * torch.tensor([1, 1, 0.3, 0.3]),
        ],
        dim=2,
    )
    boxes[1, 2, 0] = -1  # one padding row
    flipped_boxes = centernet.mirror_boxes(boxes)
    assert torch.equal(flipped_boxes[..., 0], boxes[..., 0]) and torch.equal(flipped_boxes[1, 2], boxes[1, 2])
    plain, mirrored = centernet.encode(boxes, 2, 8, 8), centernet.encode(flipped_boxes, 2, 8, 8)
    assert plain.mask.sum() == 11  # no two centres share a cell, so no target is overwritten
    assert torch.allclose(mirrored.heatmap, plain.heatmap.flip(-1), atol=1e-6)
    assert torch.equal(mirrored.mask, plain.mask.flip(-1))
    assert torch.allclose(mirrored.size, plain.size.flip(-1))
    cells = mirrored.mask
    assert torch.allclose(mirrored.offset[:, 0][cells], 1 - plain.offset[:, 0].flip(-1)[cells], atol=1e-5)
    assert torch.allclose(mirrored.offset[:, 1][cells], plain.offset[:, 1].flip(-1)[cells], atol=1e-6)
    # The losses do not care which way round the world is.
    logits = torch.randn(4, 2, 8, 8, generator=generator)
    same = (
        centernet.focal_loss(logits.flip(-1), mirrored.heatmap),
        centernet.focal_loss(logits, plain.heatmap),
    )
    assert same[0].item() == pytest.approx(same[1].item(), rel=1e-5)
    lanes = labelled_batch(generator, 4)["lanes"].float()
    mask_logits = torch.randn(4, 32, 32, generator=generator)
    a = segmentation_loss(mask_logits, lanes, 2.0)
    b = segmentation_loss(mask_logits.flip(-1), lanes.flip(-1), 2.0)
    assert all(a[k].item() == pytest.approx(b[k].item(), rel=1e-5) for k in a)


def test_each_task_loss_falls(trained):
    _, history = trained
    for task, ratio in (("detection", 0.5), ("drivable", 0.5), ("lanes", 0.85)):
        start, end = mean(history, task, slice(0, 5)), mean(history, task, slice(-15, None))
        assert end < ratio * start, (task, start, end)
    assert mean(history, "drivable_iou", slice(-15, None)) > 0.7
    assert {"det_heatmap", "det_size", "det_offset", "drivable_dice", "lanes_pixel", "lanes_iou"} <= set(
        history[-1]
    )


def test_decode_recovers_a_box_after_training(trained):
    objective, _ = trained
    image, _, _, rows = render_scene(32, (12, 2, 30), [(0, 6, 14, 10, 9)], torch.zeros(3, 32, 32))
    clip = image[None, :, None].expand(-1, -1, 4, -1, -1)
    (found,) = objective.detect(clip, threshold=0.3)
    assert len(found) >= 1
    best = found[0]
    assert int(best[0]) == 0
    iou = centernet.box_iou(torch.tensor([rows[0][1:]]), best[None, 2:]).item()
    assert iou > 0.5, (rows, found)


def test_shared_loop_checkpoint_round_trip(tmp_path):
    spec = build_registry().get("encoder", "yolopv2")
    generator = torch.Generator().manual_seed(1)

    def batches():
        while True:
            yield labelled_batch(generator, 4)

    out = pretrain(
        spec,
        {"width": 8},
        {"neck_channels": 8},
        {"steps": 3, "batch_size": 4, "checkpoint_every": 1000, "image_size": 32},
        batches(),
        tmp_path / "yolopv2.pt",
        progress=False,
    )
    encoder = yolopv2.build(checkpoint=out)
    saved = torch.load(out, weights_only=True)["state_dict"]
    assert set(encoder.state_dict()) == set(saved)
    assert all(torch.equal(value, saved[name]) for name, value in encoder.state_dict().items())
    with pytest.raises(CheckpointError, match="width"):
        yolopv2.build(checkpoint=out, width=16)
    with pytest.raises(CheckpointError, match="'yolopv2'"):
        build_registry().get("encoder", "dpc").build(checkpoint=out)


def test_bad_labels_and_options_name_the_fix():
    objective = yolopv2.build_objective(yolopv2.build(width=8), {"num_classes": 1, "neck_channels": 8})
    batch = labelled_batch(torch.Generator().manual_seed(2), 2, max_boxes=2)
    batch["boxes"][0, 0, 0] = 1
    with pytest.raises(ValueError, match="num_classes.*at least 2"):
        objective(batch)
    with pytest.raises(ValueError, match="unknown yolopv2 option 'anchors'"):
        yolopv2.build_objective(yolopv2.build(width=8), {"anchors": 9})
    with pytest.raises(ValueError, match="'lanes_weight'"):
        yolopv2.build_objective(yolopv2.build(width=8), {"lanes_weight": -1})
    with pytest.raises(ValueError, match="'proj_dim'"):
        yolopv2.build(width=8, proj_dim=16)
    with pytest.raises(ValueError, match="'layout' needs 'torchscript'"):
        yolopv2.build(width=8, layout="frame")


# ----------------------------------------------------------------------------- own encoder (TorchScript)
class ClipModel(nn.Module):
    """A user's clip encoder with a learned projection: (B, 3, T, H, W) -> {"fmap", "proj"}."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv3d(3, 6, 3, stride=(1, 2, 2), padding=1)
        self.head = nn.Linear(6, 4)

    def forward(self, clips: torch.Tensor) -> dict[str, torch.Tensor]:
        fmap = torch.relu(self.conv(clips))
        return {"fmap": fmap, "proj": self.head(fmap.mean(dim=(2, 3, 4)))}


class FrameModel(nn.Module):
    """A user's YOLOPv2-style 2-D backbone: images (N, 3, H, W) -> (N, C, H/4, W/4)."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, 5, 4, stride=4)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.conv(images))


class WrongKeys(ClipModel):
    def forward(self, clips: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"features": self.conv(clips)}


class WrongRank(ClipModel):
    def forward(self, clips: torch.Tensor) -> dict[str, torch.Tensor]:
        fmap = self.conv(clips)
        return {"fmap": fmap.mean(dim=2), "proj": self.head(fmap.mean(dim=(2, 3, 4)))}


def script(module: nn.Module, path) -> str:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit is deprecated, still what users have
        torch.jit.script(module).save(str(path))
    return str(path)


def test_own_clip_encoder_from_torchscript(tmp_path):
    torch.manual_seed(0)
    model = ClipModel().eval()
    encoder = (
        build_registry().get("encoder", "yolopv2").build(torchscript=script(model, tmp_path / "clip.pt"))
    )
    clips = torch.rand(2, 3, 4, 32, 32)
    with torch.no_grad():
        taps, expected = encoder(clips), model(clips)
    assert torch.allclose(taps["fmap"], expected["fmap"]) and torch.allclose(taps["proj"], expected["proj"])
    assert feature_shapes(encoder, 32) == {"fmap": (6, 4, 16, 16), "proj": (4,)}
    encoder.eval().requires_grad_(False)  # what the harness does to a frozen encoder
    with pytest.raises(TypeError, match="already trained"):
        yolopv2.build_objective(encoder, {})


def test_own_frame_encoder_is_applied_per_frame(tmp_path):
    torch.manual_seed(0)
    model = FrameModel().eval()
    encoder = yolopv2.build(torchscript=script(model, tmp_path / "frame.pt"), layout="frame")
    clips = torch.rand(2, 3, 4, 32, 32)
    with torch.no_grad():
        taps = encoder(clips)
        per_frame = torch.stack([model(clips[:, :, t]) for t in range(4)], dim=2)
    assert taps["fmap"].shape == (2, 5, 4, 8, 8) and set(taps) == {"fmap"}  # a frame backbone has no proj
    assert torch.allclose(taps["fmap"], per_frame, atol=1e-6)


@pytest.mark.parametrize(
    ("model", "layout", "message"),
    [
        (WrongKeys(), "clip", r"(?s)lacks \['fmap'\].*a 'clip' encoder must map clips"),
        (
            WrongRank(),
            "clip",
            r"fmap must be a float tensor of rank 5, got a torch.float32 tensor of shape \(1, 6, 32, 32\)",
        ),
        (ClipModel(), "frame", r"failed on a zero clip.*layout 'frame'.*3 channels.*set layout: clip"),
        (FrameModel(), "clip", r"failed on a zero clip.*layout 'clip'.*4D.*set layout: frame"),
    ],
)
def test_own_encoder_breaking_the_contract_is_rejected_at_build(tmp_path, model, layout, message):
    path = script(model, tmp_path / "bad.pt")
    with pytest.raises(ContractError, match=message):
        yolopv2.build(torchscript=path, layout=layout)


def test_own_encoder_bad_files_and_options(tmp_path):
    with pytest.raises(FileNotFoundError, match="'torchscript'"):
        yolopv2.build(torchscript=tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not a TorchScript file"):
        yolopv2.build(torchscript=junk)
    good = script(ClipModel(), tmp_path / "clip.pt")
    with pytest.raises(ValueError, match="'width' does not apply"):
        yolopv2.build(torchscript=good, width=8)
    with pytest.raises(ValueError, match="either 'checkpoint'"):
        yolopv2.build(torchscript=good, checkpoint=good)
    with pytest.raises(ValueError, match="'layout' must be one of"):
        yolopv2.build(torchscript=good, layout="video")
