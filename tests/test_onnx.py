"""ONNX export and the onnx encoder plugin: numerical match with torch, batch sizes, contract checks."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch
from driving_helpers import TINY_SUITE
from onnx import TensorProto, helper

from offenc_bench.plugins import get_registry
from offenc_bench.pretrain.onnx_io import OnnxContractError, export_encoder, load_onnx_encoder


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    encoder = get_registry().get("encoder", "random").build(width=8)
    path = export_encoder(encoder, tmp_path_factory.mktemp("onnx") / "random.onnx", image_size=32,
                          metadata={"encoder": "random"})
    return encoder.eval(), path


@pytest.mark.parametrize("batch", [1, 10])
def test_onnxruntime_matches_torch(exported, batch):
    encoder, path = exported
    clips = torch.rand(batch, 3, 4, 32, 32, generator=torch.Generator().manual_seed(batch))
    with torch.inference_mode():
        expected = encoder(clips)
    got = load_onnx_encoder(path)(clips)
    for name in ("fmap", "proj"):
        assert got[name].shape == expected[name].shape
        assert (got[name] - expected[name]).abs().max().item() < 1e-4


def test_export_is_opset_17_with_dynamic_batch_and_metadata(exported):
    _, path = exported
    model = onnx.load(str(path))
    assert model.opset_import[0].version == 17
    assert model.graph.input[0].type.tensor_type.shape.dim[0].dim_param == "batch"
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["offenc_bench.image_size"] == "32" and meta["offenc_bench.encoder"] == "random"


def test_plugin_builds_from_a_path_and_rejects_bad_options(exported):
    _, path = exported
    spec = get_registry().get("encoder", "onnx")
    encoder = spec.build(path=str(path))
    assert encoder(torch.rand(2, 3, 4, 32, 32))["proj"].shape == (2, 128)
    assert not spec.trainable and not list(encoder.parameters())
    with pytest.raises(ValueError, match="needs options.path"):
        spec.build()
    with pytest.raises(ValueError, match="unknown onnx option 'width' \\(allowed: path, threads\\)"):
        spec.build(path=str(path), width=3)
    with pytest.raises(ValueError, match=r"expects clips \(B, 3, 4, 32, 32\)"):
        encoder(torch.rand(1, 3, 4, 64, 64))


def _save(tmp_path, name, inputs, outputs, nodes):
    graph = helper.make_graph(nodes, name, inputs, outputs)
    path = tmp_path / f"{name}.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    return path


def _clips(name="clips", dims=("batch", 3, 4, 8, 8), elem=TensorProto.FLOAT):
    return helper.make_tensor_value_info(name, elem, list(dims))


def _pool_nodes(src="clips"):
    return [
        helper.make_node("Identity", [src], ["fmap"]),
        helper.make_node("ReduceMean", [src], ["proj"], axes=[2, 3, 4], keepdims=0),
    ]


def _outputs(fmap_elem=TensorProto.FLOAT):
    return [helper.make_tensor_value_info("fmap", fmap_elem, ["batch", 3, 4, 8, 8]),
            helper.make_tensor_value_info("proj", TensorProto.FLOAT, ["batch", 3])]


def test_a_hand_built_contract_file_runs(tmp_path):
    path = _save(tmp_path, "good", [_clips()], _outputs(), _pool_nodes())
    taps = load_onnx_encoder(path)(torch.full((2, 3, 4, 8, 8), 0.5))
    assert np.allclose(taps["proj"].numpy(), 0.5)


def test_a_file_with_dynamic_height_and_width_runs_at_any_image_size(tmp_path):
    dims = ("batch", 3, 4, "height", "width")
    outputs = [helper.make_tensor_value_info("fmap", TensorProto.FLOAT, list(dims)),
               helper.make_tensor_value_info("proj", TensorProto.FLOAT, ["batch", 3])]
    encoder = load_onnx_encoder(_save(tmp_path, "dynamic", [_clips(dims=dims)], outputs, _pool_nodes()))
    assert encoder.dynamic_spatial
    for size in (8, 20):
        clips = torch.rand(2, 3, 4, size, size + 4, generator=torch.Generator().manual_seed(size))
        taps = encoder(clips)
        assert taps["fmap"].shape == (2, 3, 4, size, size + 4)
        assert torch.allclose(taps["proj"], clips.mean(dim=(2, 3, 4)), atol=1e-6)
    with pytest.raises(ValueError, match=r"expects clips \(B, 3, 4, H, W\), got \(2, 3, 5, 8, 8\)"):
        encoder(torch.rand(2, 3, 5, 8, 8))


def test_an_exported_convolutional_encoder_with_dynamic_axes_matches_torch_at_two_sizes(tmp_path):
    encoder = get_registry().get("encoder", "random").build(width=8).eval()
    path = export_encoder(encoder, tmp_path / "dynamic.onnx", image_size=32, dynamic_spatial=True)
    onnx_encoder = load_onnx_encoder(path)
    shapes = {}
    for size in (32, 64):
        clips = torch.rand(3, 3, 4, size, size, generator=torch.Generator().manual_seed(size))
        with torch.inference_mode():
            expected = encoder(clips)
        got = onnx_encoder(clips)
        for name in ("fmap", "proj"):
            assert got[name].shape == expected[name].shape
            assert (got[name] - expected[name]).abs().max().item() < 1e-4
        shapes[size] = tuple(got["fmap"].shape)
    assert shapes[64][3:] == tuple(2 * d for d in shapes[32][3:])  # the map grows with the image


def test_a_file_with_fixed_height_and_width_refuses_another_size(tmp_path):
    encoder = load_onnx_encoder(_save(tmp_path, "fixed", [_clips()], _outputs(), _pool_nodes()))
    assert not encoder.dynamic_spatial
    with pytest.raises(ValueError, match=r"expects clips \(B, 3, 4, 8, 8\), got \(1, 3, 4, 16, 16\)"):
        encoder(torch.rand(1, 3, 4, 16, 16))


def test_a_dynamic_time_axis_is_rejected(tmp_path):
    dims = ("batch", 3, "time", 8, 8)
    path = _save(tmp_path, "dyntime", [_clips(dims=dims)], _outputs(), _pool_nodes())
    with pytest.raises(OnnxContractError, match="with a fixed T"):
        load_onnx_encoder(path)


def test_wrong_input_name_is_rejected_with_the_contract(tmp_path):
    path = _save(tmp_path, "badname", [_clips("frames")], _outputs(), _pool_nodes("frames"))
    with pytest.raises(OnnxContractError, match=r"expected exactly one named 'clips'.*an ONNX encoder has"):
        load_onnx_encoder(path)


def test_wrong_rank_is_rejected(tmp_path):
    inputs = [_clips(dims=("batch", 3, 8, 8))]
    nodes = [helper.make_node("Identity", ["clips"], ["fmap"]),
             helper.make_node("ReduceMean", ["clips"], ["proj"], axes=[2, 3], keepdims=0)]
    outputs = [helper.make_tensor_value_info("fmap", TensorProto.FLOAT, ["batch", 3, 8, 8]),
               helper.make_tensor_value_info("proj", TensorProto.FLOAT, ["batch", 3])]
    with pytest.raises(OnnxContractError, match="of rank 4, expected tensor\\(float\\) of rank 5"):
        load_onnx_encoder(_save(tmp_path, "badrank", inputs, outputs, nodes))


def test_non_float_output_is_rejected(tmp_path):
    nodes = [helper.make_node("Cast", ["clips"], ["fmap"], to=TensorProto.INT64),
             helper.make_node("ReduceMean", ["clips"], ["proj"], axes=[2, 3, 4], keepdims=0)]
    path = _save(tmp_path, "badtype", [_clips()], _outputs(TensorProto.INT64), nodes)
    with pytest.raises(OnnxContractError, match="output 'fmap' is tensor\\(int64\\)"):
        load_onnx_encoder(path)


def test_garbage_and_missing_files(tmp_path):
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not a model")
    with pytest.raises(OnnxContractError, match="onnxruntime cannot load it"):
        load_onnx_encoder(garbage)
    with pytest.raises(FileNotFoundError, match="not found"):
        load_onnx_encoder(tmp_path / "missing.onnx")


SUITE = TINY_SUITE.replace("SUITE", "backend")


def test_suite_can_run_a_frozen_encoder_on_onnxruntime_and_says_so(tmp_path):
    import json

    from offenc_bench.cli import main

    results = {}
    for backend in ("torch", "onnxruntime"):
        suite = tmp_path / f"{backend}.yaml"
        suite.write_text(SUITE.replace("ENCODER", f"{{name: random, options: {{width: 8}}, backend: {backend}}}"))
        assert main(["run", str(suite), "--out", str(tmp_path / backend)]) == 0
        [run] = (p for p in (tmp_path / backend / "backend").iterdir() if p.is_dir())
        results[backend] = json.loads((run / "result.json").read_text())
        assert (run / "encoder.onnx").exists() == (backend == "onnxruntime")
    assert {b: r["inference_backend"] for b, r in results.items()} == {"torch": "torch", "onnxruntime": "onnxruntime"}
    assert results["torch"]["encoder_shapes"] == results["onnxruntime"]["encoder_shapes"]
    assert results["torch"]["run_id"] != results["onnxruntime"]["run_id"]


def test_trainable_encoder_cannot_use_onnxruntime(tmp_path, capsys):
    from offenc_bench.cli import main

    suite = tmp_path / "e2e.yaml"
    suite.write_text(SUITE.replace("ENCODER", "{name: e2e, options: {width: 8}, backend: onnxruntime}"))
    assert main(["validate", str(suite)]) == 2
    assert "only frozen encoders can run on onnxruntime" in capsys.readouterr().err


def test_a_suite_runs_a_dynamic_axes_onnx_file_at_its_own_image_size(tmp_path):
    import json

    from offenc_bench.cli import main

    # exported at 16 px, run by a suite whose env renders 32 px: the shapes come from the probe pass at 32
    encoder = get_registry().get("encoder", "random").build(width=8).eval()
    path = export_encoder(encoder, tmp_path / "conv.onnx", image_size=16, dynamic_spatial=True)
    suite = tmp_path / "dynamic.yaml"
    suite.write_text(SUITE.replace("ENCODER", f"{{name: onnx, options: {{path: {path}}}}}"))
    assert main(["run", str(suite), "--out", str(tmp_path / "out")]) == 0
    [run] = (p for p in (tmp_path / "out" / "backend").iterdir() if p.is_dir())
    shapes = json.loads((run / "result.json").read_text())["encoder_shapes"]
    with torch.inference_mode():
        expected = encoder(torch.rand(1, 3, 4, 32, 32))["fmap"].shape[1:]
    assert shapes["fmap"] == list(expected)
