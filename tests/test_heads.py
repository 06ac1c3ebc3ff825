"""The six head plugins (pro1d, avg1d, avg2d x s, xl) on taps of a narrow encoder."""

from __future__ import annotations

import math

import pytest
import torch
from offenc_bench_plugins.encoders.backbones.resnet3d import build_resnet3d
from offenc_bench_plugins.heads import avg1d, avg2d, pro1d
from offenc_bench_plugins.heads.common import HEAD_SIZES, OUTPUT_GAIN, build_conv_head, build_fc_head
from torch import nn

from offenc_bench.contracts import HeadSpec
from offenc_bench.plugins import build_registry

HEADS = [f"{kind}_{size}" for kind in ("pro1d", "avg1d", "avg2d") for size in ("s", "xl")]


@pytest.fixture(scope="module")
def registry():
    return build_registry()


@pytest.fixture(scope="module")
def taps():
    """Taps of a width-8 encoder at 64 px: fmap (3, 64, 1, 4, 4), proj (3, 128)."""
    model = build_resnet3d({"width": 8}).eval()
    with torch.inference_mode():
        return model(torch.rand(3, 3, 4, 64, 64))


def _layers(net: nn.Module, kind: type) -> list[nn.Module]:
    return [m for m in net.modules() if isinstance(m, kind)]


def test_all_six_heads_are_registered(registry):
    assert set(HEADS) <= set(registry.names("head"))
    assert all(isinstance(registry.get("head", name), HeadSpec) for name in HEADS)


@pytest.mark.parametrize("name", HEADS)
@pytest.mark.parametrize("output_dim", [1, 2])
def test_head_output_shapes(registry, taps, name, output_dim):
    head = registry.get("head", name)
    features = head.reduce(taps)
    expected = {"pro1d": (128,), "avg1d": (64,), "avg2d": (64, 4, 4)}[name.split("_")[0]]
    assert tuple(features.shape) == (3, *expected)
    assert features.dtype == torch.float32 and features.is_contiguous()
    net = head.build(expected, output_dim)
    out = net(features.clone())  # rollout storage holds copies of inference tensors
    assert tuple(out.shape) == (3, output_dim)
    out.sum().backward()
    assert all(p.grad is not None for p in net.parameters())


@pytest.mark.parametrize("name", HEADS)
def test_head_layer_sizes_follow_the_table(registry, name):
    kind, size = name.split("_")
    shape = (32, 4, 4) if kind == "avg2d" else (32,)
    net = registry.get("head", name).build(shape, 1)
    convs, linears = _layers(net, nn.Conv2d), _layers(net, nn.Linear)
    assert [c.out_channels for c in convs] == (list(HEAD_SIZES[size]["conv"]) if kind == "avg2d" else [])
    assert all(c.kernel_size == (2, 2) and c.stride == (1, 1) for c in convs)
    assert [lin.out_features for lin in linears] == [*HEAD_SIZES[size]["fc"], 1]
    assert sum(isinstance(m, nn.ReLU) for m in net.modules()) == len(convs) + len(linears) - 1


def test_paper_avg2d_xl_flattens_4x4x2048_to_2048():
    net = build_conv_head((2048, 4, 4), 1, size="xl")
    assert _layers(net, nn.Linear)[0].in_features == 2 * 2 * 512


@pytest.mark.parametrize("module", [pro1d, avg1d, avg2d])
def test_reduce_is_parameter_free_and_per_sample(module, taps):
    assert not isinstance(module.reduce, nn.Module)
    batched = module.reduce(taps)
    for i in range(3):
        alone = module.reduce({k: v[i : i + 1] for k, v in taps.items()})
        assert torch.allclose(batched[i : i + 1], alone)


def test_reduce_values_and_dtype():
    fmap = torch.rand(2, 8, 3, 4, 5, dtype=torch.float64)
    taps = {"fmap": fmap.transpose(3, 4), "proj": torch.rand(16, 2).T}  # non-contiguous on purpose
    assert torch.allclose(avg1d.reduce(taps), fmap.mean(dim=(2, 3, 4)).float())
    assert torch.allclose(avg2d.reduce(taps), fmap.transpose(3, 4).mean(dim=2).float())
    for out in (pro1d.reduce(taps), avg1d.reduce(taps), avg2d.reduce(taps)):
        assert out.dtype == torch.float32 and out.is_contiguous()


def test_reduce_errors_name_the_missing_tap():
    with pytest.raises(ValueError, match="no 'fmap' tap"):
        avg1d.reduce({"proj": torch.zeros(1, 4)})
    with pytest.raises(ValueError, match="'proj' should have 2 dims"):
        pro1d.reduce({"fmap": torch.zeros(1, 2, 1, 1, 1), "proj": torch.zeros(4)})


def test_he_init_statistics():
    net = build_conv_head((64, 5, 5), 8, size="s")  # 8 outputs: 400 output weights for a stable std
    conv1, conv2 = _layers(net, nn.Conv2d)
    hidden = _layers(net, nn.Linear)
    for layer in (conv1, conv2, *hidden[:-1]):
        fan_in = layer.weight[0].numel()
        assert layer.weight.std().item() == pytest.approx(math.sqrt(2 / fan_in), rel=0.1)
        assert layer.bias.abs().max() == 0
    out = hidden[-1]
    assert out.weight.std().item() == pytest.approx(OUTPUT_GAIN / math.sqrt(out.in_features), rel=0.2)
    assert out.bias.abs().max() == 0


def test_output_gain_can_be_raised_for_a_critic():
    net = build_fc_head((400,), 8, size="xl", output_gain=1.0)
    out = _layers(net, nn.Linear)[-1]
    assert out.weight.std().item() == pytest.approx(1 / math.sqrt(100), rel=0.2)


def test_avg2d_rejects_a_too_small_feature_map():
    with pytest.raises(ValueError, match=r"too small: 2x2 .* at least 3x3\. Use a bigger image_size"):
        build_conv_head((64, 2, 2), 1, size="xl")
    build_conv_head((8, 3, 3), 1, size="s")  # the smallest map that fits


def test_avg2d_on_a_32px_encoder_says_what_to_change(registry):
    model = build_resnet3d({"width": 8}).eval()
    with torch.inference_mode():
        features = avg2d.reduce(model(torch.rand(1, 3, 4, 32, 32)))
    with pytest.raises(ValueError, match="maxpool false"):
        registry.get("head", "avg2d_s").build(tuple(features.shape[1:]), 1)


def test_shape_errors():
    with pytest.raises(ValueError, match=r"feature vector \(D,\)"):
        build_fc_head((8, 4, 4), 1, size="s")
    with pytest.raises(ValueError, match=r"feature map \(C, H, W\)"):
        build_conv_head((8,), 1, size="s")
    with pytest.raises(ValueError, match="head option 'size' must be one of 's', 'xl'"):
        build_fc_head((8,), 1, size="m")
    net = build_fc_head((8,), 1, size="s")
    with pytest.raises(ValueError, match=r"built for features \(8,\), got input \(2, 9\)"):
        net(torch.zeros(2, 9))
