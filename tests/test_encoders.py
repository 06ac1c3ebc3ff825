"""The 3D-ResNet18 backbone and the ``random`` / ``e2e`` encoder plugins (narrow widths, small images)."""

from __future__ import annotations

import math

import pytest
import torch
from offenc_bench_plugins.encoders import e2e, random
from offenc_bench_plugins.encoders.backbones.resnet3d import (
    KINETICS_MEAN,
    KINETICS_STD,
    build_resnet3d,
    feature_shapes,
    group_count,
    resolve_options,
)
from torch import nn

from offenc_bench.plugins import build_registry


@pytest.fixture(scope="module")
def registry():
    return build_registry()


@pytest.mark.parametrize(
    ("options", "size", "fmap"),
    [
        ({"width": 8}, 32, (64, 1, 2, 2)),
        ({"width": 8}, 48, (64, 1, 3, 3)),
        ({"width": 8}, (32, 64), (64, 1, 2, 4)),
        ({"width": 16}, 64, (128, 1, 4, 4)),
        ({"width": 16}, 128, (128, 1, 8, 8)),  # width 16 at 128 px: (128, 1, 8, 8), as README's encoder table says
        ({"width": 12, "maxpool": True}, 64, (96, 1, 2, 2)),
        ({"width": 8, "out_channels": 32}, 64, (32, 1, 4, 4)),
        ({"width": 8, "norm": "group"}, 64, (64, 1, 4, 4)),
    ],
)
def test_output_shapes(options, size, fmap):
    model = build_resnet3d(options).eval()
    h, w = (size, size) if isinstance(size, int) else size
    with torch.no_grad():
        taps = model(torch.rand(2, 3, 4, h, w))
    assert set(taps) == {"fmap", "proj"}
    assert tuple(taps["fmap"].shape) == (2, *fmap)
    assert tuple(taps["proj"].shape) == (2, 128)
    assert all(t.dtype == torch.float32 for t in taps.values())
    assert feature_shapes(model, size) == {"fmap": fmap, "proj": (128,)}


def test_paper_preset_reaches_the_paper_shape():
    model = build_resnet3d({"preset": "paper"})
    assert model.options == {**model.options, "width": 64, "maxpool": True, "out_channels": 2048}
    # the paper: "the 2048 features from the projection layer"
    assert feature_shapes(model, 128) == {"fmap": (2048, 1, 4, 4), "proj": (2048,)}


def test_explicit_options_override_the_preset():
    model = build_resnet3d({"preset": "paper", "width": 8, "out_channels": 64, "proj_dim": 32})
    assert (model.options["width"], model.options["maxpool"]) == (8, True)
    assert feature_shapes(model, 128) == {"fmap": (64, 1, 4, 4), "proj": (32,)}


def test_time_axis_goes_4_4_2_1_1():
    model = build_resnet3d({"width": 8}).eval()
    frames = []
    for stage in [model.stem, *model.stages]:
        stage.register_forward_hook(lambda mod, inp, out: frames.append(out.shape[2]))
    with torch.no_grad():
        model(torch.rand(1, 3, 4, 32, 32))
    assert frames == [4, 4, 2, 1, 1]


def test_normalisation_is_inside_the_encoder():
    model = build_resnet3d({"width": 8}).eval()
    mean = torch.tensor(KINETICS_MEAN).view(1, 3, 1, 1, 1)
    std = torch.tensor(KINETICS_STD).view(1, 3, 1, 1, 1)
    assert model.normalize(mean).abs().max() < 1e-6
    assert torch.allclose(model.normalize(mean + std), torch.ones(1, 3, 1, 1, 1))
    # A clip of the mean colour normalises to zero; bias-free convs and identity norms keep it zero.
    with torch.no_grad():
        taps = model(mean.expand(1, 3, 4, 32, 32).contiguous())
    assert taps["fmap"].abs().max() < 1e-5


def test_rejects_uint8_and_wrong_layout():
    model = build_resnet3d({"width": 8}).eval()
    with pytest.raises(ValueError, match="uint8"):
        model(torch.zeros(1, 3, 4, 32, 32, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"\(B, 3, T, H, W\)"):
        model(torch.zeros(1, 4, 3, 32, 32))


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"widht": 8}, r"unknown encoder option 'widht'; did you mean 'width'\? \(allowed: preset, width, maxpool"),
        ({"width": 0}, r"'width' must be an integer in \[1, 1024\], got 0"),
        ({"width": 100000}, r"'width' must be an integer in \[1, 1024\], got 100000"),
        ({"width": "16"}, r"'width' must be an integer in \[1, 1024\]"),
        ({"width": True}, r"'width' must be an integer in \[1, 1024\]"),
        ({"maxpool": "yes"}, "'maxpool' must be true or false"),
        ({"out_channels": 0}, r"'out_channels' must be an integer in \[1, 16384\] or null"),
        ({"proj_dim": -1}, r"'proj_dim' must be an integer in \[1, 16384\]"),
        ({"norm": "layer"}, r"encoder option 'norm' must be one of 'batch', 'group', got 'layer'"),
        ({"preset": "huge"}, r"encoder option 'preset' must be one of 'paper' or null, got 'huge'"),
        ({"seed": 1.5}, "'seed' must be an integer or null"),
    ],
)
def test_option_errors(options, message):
    with pytest.raises(ValueError, match=message):
        build_resnet3d(options)


def test_resolve_order_defaults_plugin_preset_user():
    assert resolve_options({})["norm"] == "batch"
    assert resolve_options({}, {"norm": "group"})["norm"] == "group"
    assert resolve_options({"norm": "batch"}, {"norm": "group"})["norm"] == "batch"
    assert resolve_options({"preset": "paper"}, {"width": 8})["width"] == 64


def _weights(model: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in model.parameters()]


def test_seeded_init_is_deterministic_and_leaves_the_global_rng_alone():
    torch.manual_seed(123)
    expected_next = torch.rand(1)
    torch.manual_seed(123)
    a = _weights(build_resnet3d({"width": 8, "seed": 3}))
    assert torch.equal(torch.rand(1), expected_next)
    b = _weights(build_resnet3d({"width": 8, "seed": 3}))
    c = _weights(build_resnet3d({"width": 8, "seed": 4}))
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(a, c, strict=True))


def test_seed_none_draws_from_the_global_rng():
    torch.manual_seed(5)
    a = _weights(build_resnet3d({"width": 8, "seed": None}))
    torch.manual_seed(5)
    b = _weights(build_resnet3d({"width": 8, "seed": None}))
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_he_init_statistics():
    model = build_resnet3d({"width": 16})
    conv = model.stages[3][1].conv2  # 128 -> 128, 3x3x3: fan_in 3456, 442k weights
    fan_in = conv.weight[0].numel()
    assert conv.weight.std().item() == pytest.approx(math.sqrt(2 / fan_in), rel=0.05)
    assert conv.weight.mean().abs().item() < 0.05 * math.sqrt(2 / fan_in)
    hidden, out = model.proj[0], model.proj[2]
    assert hidden.weight.std().item() == pytest.approx(math.sqrt(2 / 128), rel=0.1)
    assert out.weight.std().item() == pytest.approx(math.sqrt(1 / 128), rel=0.1)
    assert all(m.bias.abs().max() == 0 for m in (hidden, out))


def test_feature_shapes_leaves_batchnorm_statistics_and_mode_alone():
    model = build_resnet3d({"width": 8})
    assert model.training
    feature_shapes(model, 32)
    assert model.training
    assert all(
        m.running_mean.abs().max() == 0 and m.num_batches_tracked == 0
        for m in model.modules()
        if isinstance(m, nn.BatchNorm3d)
    )


def test_group_count_keeps_at_least_four_channels_per_group():
    assert [group_count(c) for c in (8, 16, 24, 64, 128, 2048)] == [2, 4, 6, 16, 32, 32]
    assert group_count(3) == 1


def test_plugins_are_registered(registry):
    spec = registry.get("encoder", "random")
    assert spec.trainable is False
    model = spec.build(width=8)
    assert model.options["norm"] == "batch"
    assert feature_shapes(model, 32)["fmap"] == (64, 1, 2, 2)
    assert registry.get("encoder", "e2e").trainable is True
    assert registry.get("encoder", "random").build is random.build


def test_e2e_defaults_to_groupnorm_and_is_batch_independent():
    model = e2e.build(width=8)
    assert model.options["norm"] == "group"
    assert not any(isinstance(m, nn.BatchNorm3d) for m in model.modules())
    clips = torch.rand(3, 3, 4, 32, 32)
    with torch.no_grad():
        batched = model(clips)["proj"]  # train mode
        alone = model.eval()(clips[:1])["proj"]
    assert torch.allclose(batched[:1], alone, atol=1e-5)


def test_e2e_gradients_reach_every_backbone_parameter(registry):
    model = registry.get("encoder", "e2e").build(width=8)
    head = registry.get("head", "avg2d_s")
    taps = model(torch.rand(2, 3, 4, 48, 48))
    features = head.reduce(taps)
    net = head.build(tuple(features.shape[1:]), 1)
    net(features).sum().backward()
    backbone = [*model.stem.parameters(), *model.stages.parameters()]
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in backbone)
    # proj is trained through pro1d heads; with avg2d it gets no gradient.
    assert all(p.grad is None for p in model.proj.parameters())
