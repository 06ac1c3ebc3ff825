"""ONNX export and the onnx encoder plugin: numerical match with torch, batch sizes, contract checks."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper

from offenc_bench.onnx_io import OnnxContractError, export_encoder, load_onnx_encoder
from offenc_bench.plugins import get_registry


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
    with pytest.raises(ValueError, match="unknown onnx encoder option"):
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


SUITE = """\
suite: backend
routes: {file: routes_training.xml, ids: ["31"]}
env: {name: highway, options: {image_size: 32}}
episode: {max_steps: 10}
encoders: [ENCODER]
heads: [avg1d_s]
algorithm: {name: ppo, options: {num_steps_per_env: 8}}
seeds: [0]
num_envs: 2
budget: {episodes: 1}
evaluation: {max_steps: 20}
"""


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
