"""``offenc_bench.testing`` and ``offenc-bench check-plugin``: every built-in plugin keeps its contract, and
a plugin that breaks one is told what is wrong and how to fix it."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch

from offenc_bench import EncoderSpec, HeadSpec
from offenc_bench.cli import main
from offenc_bench.plugins import get_registry
from offenc_bench.testing import check_algorithm, check_encoder, check_env, check_head

REGISTRY = get_registry()
BUILT_IN = lambda kind: [n for n in REGISTRY.names(kind) if REGISTRY.entries[kind][n].distribution == "offenc-bench"]  # noqa: E731


@pytest.mark.parametrize("name", [n for n in BUILT_IN("encoder") if n != "onnx"])
def test_built_in_encoders_conform(name):
    options = {"width": 8} if name not in ("state",) else {}
    assert check_encoder(REGISTRY.get("encoder", name), options) == []


def test_the_onnx_encoder_conforms_on_an_exported_file(tmp_path):
    from offenc_bench.pretrain.onnx_io import export_encoder

    path = export_encoder(REGISTRY.get("encoder", "random").build(width=4).eval(), tmp_path / "e.onnx", 32)
    assert check_encoder(REGISTRY.get("encoder", "onnx"), {"path": str(path)}) == []


@pytest.mark.parametrize("name", BUILT_IN("head"))
def test_built_in_heads_conform(name):
    assert check_head(REGISTRY.get("head", name)) == []


@pytest.mark.parametrize("name", [n for n in BUILT_IN("env") if n != "carla"])  # carla needs a server
def test_built_in_envs_conform(name):
    assert check_env(REGISTRY.get("env", name)) == []


def test_the_built_in_algorithm_conforms():
    assert check_algorithm(REGISTRY.get("algorithm", "ppo")) == []


class _Flat(torch.nn.Module):
    def forward(self, clips):
        return clips.mean(dim=(2, 3, 4))  # a tensor, not the taps mapping


class _BatchStats(torch.nn.Module):
    def forward(self, clips):
        pooled = clips.mean(dim=2)
        return {"fmap": (pooled - pooled.mean(dim=0)).unsqueeze(2)}  # batch statistics in eval mode


def _build_flat(**options):
    return _Flat()


def _build_batch_stats(**options):
    return _BatchStats()


def test_a_broken_encoder_is_told_what_to_fix():
    [problem] = check_encoder(EncoderSpec(name="flat", build=_build_flat))
    assert "mapping of feature taps" in problem.what and "contract" in problem.fix
    [problem] = check_encoder(EncoderSpec(name="bs", build=_build_batch_stats))
    assert "changes with the other clips of its batch" in problem.what and "GroupNorm" in problem.fix
    problems = check_encoder(EncoderSpec(name="lambda", build=lambda **o: _BatchStats()))
    assert any("does not pickle" in p.what and "module-level functions" in p.fix for p in problems)


def _reduce_fmap(taps):
    return taps["fmap"].mean(dim=(2, 3, 4))


def _build_tanh_last(shape, outputs):
    return torch.nn.Sequential(torch.nn.Linear(shape[0], outputs), torch.nn.Tanh())


def test_a_head_that_does_not_end_in_a_linear_layer_is_named():
    actor, critic = check_head(HeadSpec(name="tanh", reduce=_reduce_fmap, build=_build_tanh_last))
    assert "actor network's last layer is not an nn.Linear" in actor.what  # both networks are checked
    assert "critic network's last layer is not an nn.Linear" in critic.what


class _FloatEnv(gym.Env):
    metadata = {"render_fps": 10}
    observation_space = gym.spaces.Box(0.0, 1.0, (8, 8, 3), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros((8, 8, 3), np.float32), {}

    def step(self, action):
        return np.zeros((8, 8, 3), np.float32), 0.0, False, False, {"collision": False}


def _make_float_env(**kwargs):
    return _FloatEnv()


def test_an_env_off_contract_is_told_each_problem():
    from offenc_bench import EnvSpec

    problems = check_env(EnvSpec(name="float", make=_make_float_env), options={})
    text = "\n".join(str(p) for p in problems)
    assert "observation space" in text and "uint8" in text
    assert "reset's info lacks driving_state" in text
    assert "step's info lacks lane_invasion, route_id, route_completion, driving_state" in text


def test_check_plugin_cli_passes_ours_and_names_unknown_plugins(capsys):
    assert main(["check-plugin", "avg1d_s"]) == 0
    assert "PASS head avg1d_s: keeps the head contract" in capsys.readouterr().err
    assert main(["check-plugin", "avg1d"]) == 2
    assert "unknown plugin 'avg1d'; did you mean" in capsys.readouterr().err


def test_check_plugin_cli_fails_with_the_fix(capsys, monkeypatch):
    registry = get_registry()  # the one the CLI will use (another test may have refreshed it)
    broken = dataclasses.replace(registry.get("head", "avg1d_s"), build=_build_tanh_last)
    monkeypatch.setitem(registry.entries["head"], "avg1d_s",
                        dataclasses.replace(registry.entries["head"]["avg1d_s"], spec=broken))
    assert main(["check-plugin", "avg1d_s"]) == 1
    err = capsys.readouterr().err
    assert "FAIL head avg1d_s" in err and "fix: end with nn.Linear" in err
