"""The plugin registry: loading through entry points, provenance, failures and duplicate names."""

from __future__ import annotations

import importlib.metadata as md
import types

import pytest

import offenc_bench
from offenc_bench import AlgorithmSpec, EncoderSpec, EnvSpec, HeadSpec, hookimpl
from offenc_bench.plugins import (
    PLUGINS_ENV_VAR,
    PluginError,
    UnknownPluginError,
    build_registry,
)


def _module(name: str, **hooks) -> types.ModuleType:
    module = types.ModuleType(name)
    for hook_name, function in hooks.items():
        setattr(module, hook_name, hookimpl(function))
    return module


def _encoder_plugin(name: str, *names: str) -> types.ModuleType:
    def register_encoders(register):
        for encoder_name in names:
            register(EncoderSpec(name=encoder_name, build=lambda **options: None, description=f"{encoder_name} test"))

    return _module(name, register_encoders=register_encoders)


def test_public_api_names_are_exported():
    from offenc_bench import contracts, hookspecs

    assert {"hookimpl", "EncoderSpec", "HeadSpec", "EnvSpec", "AlgorithmSpec"} <= set(offenc_bench.__all__)
    for name in ("EncoderSpec", "HeadSpec", "EnvSpec", "AlgorithmSpec"):
        assert getattr(offenc_bench, name) is getattr(contracts, name)  # the contracts themselves, not copies
    assert offenc_bench.hookimpl.project_name == hookspecs.PROJECT_NAME == "offenc_bench"


def test_one_module_registers_several_specs_with_provenance():
    registry = build_registry([(_encoder_plugin("mine", "alpha", "beta"), "mine", "my-dist", "1.2.3")])
    assert registry.names("encoder") == ["alpha", "beta"]
    entry = registry.entries["encoder"]["alpha"]
    assert (entry.plugin, entry.distribution, entry.version) == ("mine", "my-dist", "1.2.3")
    assert registry.get("encoder", "beta").description == "beta test"


def test_every_kind_of_hook_registers_its_spec_type():
    def register_heads(register):
        register(HeadSpec(name="h", reduce=lambda taps: taps["proj"], build=lambda shape, out: None))

    def register_envs(register):
        register(EnvSpec(name="e", make=lambda **kw: None))

    def register_algorithms(register):
        register(AlgorithmSpec(name="a", train=lambda job: None, defaults={"lr": 1.0}))

    module = _module("all", register_heads=register_heads, register_envs=register_envs,
                     register_algorithms=register_algorithms)
    registry = build_registry([(module, "all", "d", "0")])
    assert registry.names("head") == ["h"] and registry.names("env") == ["e"]
    assert registry.get("algorithm", "a").defaults == {"lr": 1.0}


def test_duplicate_names_are_an_error_naming_both_distributions():
    first = (_encoder_plugin("one", "same"), "one", "dist-one", "1")
    second = (_encoder_plugin("two", "same"), "two", "dist-two", "1")
    with pytest.raises(PluginError) as err:
        build_registry([first, second])
    assert "dist-one" in str(err.value) and "dist-two" in str(err.value) and "'same'" in str(err.value)


def test_wrong_spec_type_is_rejected():
    def register_heads(register):
        register(EncoderSpec(name="oops", build=lambda **o: None))

    with pytest.raises(PluginError, match="register a HeadSpec"):
        build_registry([(_module("bad", register_heads=register_heads), "bad", "bad-dist", "0")])


def test_a_failing_hook_is_reported_and_the_rest_still_load():
    def register_encoders(register):
        raise RuntimeError("model file missing")

    broken = (_module("broken", register_encoders=register_encoders), "broken", "broken-dist", "0")
    healthy = (_encoder_plugin("ok", "fine"), "ok", "ok-dist", "0")
    registry = build_registry([broken, healthy])
    assert registry.names("encoder") == ["fine"]
    [failure] = registry.failures
    assert failure.distribution == "broken-dist" and "model file missing" in failure.error


def test_unknown_name_lists_what_exists_and_suggests_the_closest():
    registry = build_registry([(_encoder_plugin("p", "byol", "moco"), "p", "d", "0")])
    with pytest.raises(UnknownPluginError) as err:
        registry.get("encoder", "byl")
    message = str(err.value)
    assert "did you mean 'byol'" in message and "byol, moco" in message


def test_builtins_load_through_entry_points_like_third_parties(monkeypatch):
    monkeypatch.setenv(PLUGINS_ENV_VAR, "")  # built-ins only
    registry = build_registry()
    assert not registry.failures, registry.failures
    declared = {ep.name for ep in md.entry_points(group="offenc_bench") if ep.dist.name == "offenc-bench"}
    loaded = {entry.plugin for entry in registry.all()}
    assert declared == loaded
    assert {entry.distribution for entry in registry.all()} == {"offenc-bench"}
    assert {"random", "e2e"} <= set(registry.names("encoder"))
    assert set(registry.names("head")) >= {f"{h}_{s}" for h in ("pro1d", "avg1d", "avg2d") for s in ("s", "xl")}
    assert "highway" in registry.names("env") and "ppo" in registry.names("algorithm")


def test_a_broken_entry_point_is_reported_with_its_distribution(monkeypatch):
    real = md.distributions

    class BrokenDist:
        metadata = {"Name": "broken-plugin"}
        version = "9.9"
        entry_points = [md.EntryPoint(name="broken", value="no_such_module_xyz", group="offenc_bench")]

    monkeypatch.setattr(md, "distributions", lambda: [*real(), BrokenDist()])
    monkeypatch.delenv(PLUGINS_ENV_VAR, raising=False)
    registry = build_registry()
    [failure] = [f for f in registry.failures if f.distribution == "broken-plugin"]
    assert "no_such_module_xyz" in failure.error
    assert "random" in registry.names("encoder")  # the built-ins still work

    monkeypatch.setenv(PLUGINS_ENV_VAR, "")  # restricting to built-ins skips the broken distribution
    assert not [f for f in build_registry().failures if f.distribution == "broken-plugin"]
