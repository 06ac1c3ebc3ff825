"""Class paths: a suite names ``module:attribute`` instead of an installed plugin, under the allow-list rules."""

from __future__ import annotations

import hashlib
import json
import textwrap

import pytest
from driving_helpers import TINY_SUITE

from offenc_bench.cli import main
from offenc_bench.plugins import PluginError, build_registry

MODULE = '''
import torch
from offenc_bench import EncoderSpec


class Tiny(torch.nn.Module):
    def __init__(self, channels=4):
        super().__init__()
        self.conv = torch.nn.Conv3d(3, channels, kernel_size=(4, 8, 8), stride=(4, 8, 8))
        self.proj = torch.nn.Linear(channels, 6)

    def forward(self, clips):
        fmap = torch.relu(self.conv(clips - 0.5))
        return {"fmap": fmap, "proj": self.proj(fmap.mean(dim=(2, 3, 4)))}


SPEC = EncoderSpec(name="tiny", build=lambda **options: Tiny(**options), description="a class-path encoder")


def make_spec():
    return EncoderSpec(name="tiny2", build=lambda **options: Tiny(**options))


def make_model():
    return Tiny()


NOT_A_SPEC = 3
'''

SUITE = TINY_SUITE.replace("SUITE", "classpath")


@pytest.fixture
def module(tmp_path, monkeypatch, request):
    """A fresh importable module per test (a distinct name, so no test sees another's cached import)."""
    name = f"classpath_{hashlib.sha256(request.node.nodeid.encode()).hexdigest()[:10]}"
    (tmp_path / f"{name}.py").write_text(MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delenv("OFFENC_BENCH_PLUGINS", raising=False)
    return name


def _suite(tmp_path, encoder: str):
    path = tmp_path / "suite.yaml"
    path.write_text(SUITE.replace("ENCODER", encoder))
    return path


@pytest.mark.parametrize("attribute, options", [("SPEC", {"channels": 4}), ("make_spec", {})])
def test_a_suite_runs_an_encoder_named_by_class_path(tmp_path, module, attribute, options):
    path = f"{module}:{attribute}"
    suite = _suite(tmp_path, json.dumps({"name": path, "options": options}))
    assert main(["run", str(suite), "--out", str(tmp_path / "out")]) == 0
    [run] = (p for p in (tmp_path / "out" / "classpath").iterdir() if p.is_dir())
    assert run.name.startswith(f"{module}_{attribute}-avg1d_s-s0-")  # no ':' in a file name
    result = json.loads((run / "result.json").read_text())
    assert result["config"]["encoder"]["name"] == path
    assert result["encoder_shapes"]["fmap"] == [4, 1, 4, 4]
    assert path in (tmp_path / "out" / "report" / "leaderboard.md").read_text()


def test_the_registry_keeps_a_class_path_under_its_path_with_where_it_came_from(module):
    registry = build_registry([])
    spec = registry.get("encoder", f"{module}:SPEC")
    assert spec.name == f"{module}:SPEC" and spec.description == "a class-path encoder"
    entry = registry.entries["encoder"][f"{module}:SPEC"]
    assert entry.distribution == "(local module)" and entry.plugin == f"{module}:SPEC"
    assert registry.get("encoder", f"{module}:SPEC") is spec  # imported once


@pytest.mark.parametrize("attribute, message", [
    ("NOT_A_SPEC", "is int 3; a class path must name an EncoderSpec or a function of no arguments"),
    ("make_model", "is Tiny"),
    ("missing", "has no attribute 'missing'; check the name after the ':'"),
])
def test_a_class_path_to_something_else_is_refused_on_its_line(tmp_path, module, capsys, attribute, message):
    suite = _suite(tmp_path, f"{{name: '{module}:{attribute}'}}")
    assert main(["validate", str(suite)]) == 2
    err = capsys.readouterr().err
    assert f"{suite}:5: encoders[0]" in err and message in err and "Traceback" not in err


def test_a_class_path_whose_module_does_not_import_says_how_to_fix_it(tmp_path, module, capsys):
    suite = _suite(tmp_path, "{name: 'no_such_module_here.sub:SPEC'}")
    assert main(["validate", str(suite)]) == 2
    err = capsys.readouterr().err
    assert "importing 'no_such_module_here.sub' failed (ModuleNotFoundError" in err
    assert "put its folder on PYTHONPATH or pip install its package" in err


def test_a_malformed_class_path_is_refused(module):
    with pytest.raises(PluginError, match="is not a class path; write package.module:attribute"):
        build_registry([]).get("encoder", "a b:c")


def test_the_allow_list_refuses_a_local_module_and_admits_a_listed_distribution(module, monkeypatch):
    monkeypatch.setenv("OFFENC_BENCH_PLUGINS", "")
    with pytest.raises(PluginError, match=r"allows only offenc-bench, and module '.*' comes from no installed "
                                          r"distribution; add its distribution"):
        build_registry([]).get("encoder", f"{module}:SPEC")
    # the built-in distribution is always allowed: a class path into it passes the allow-list
    # (and is then refused for what it names, a build function of options rather than a spec)
    with pytest.raises(PluginError, match="calling it raised|is Module|is ResNet3D|a class path must name"):
        build_registry([]).get("encoder", "offenc_bench_plugins.encoders.random:build")


def test_a_head_can_be_a_class_path_too(tmp_path, monkeypatch):
    (tmp_path / "myhead.py").write_text(textwrap.dedent('''
        from offenc_bench.plugins import get_registry
        SPEC = get_registry().get("head", "avg1d_s")
    '''))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delenv("OFFENC_BENCH_PLUGINS", raising=False)
    spec = build_registry([]).get("head", "myhead:SPEC")
    assert spec.name == "myhead:SPEC" and spec.tap == build_registry().get("head", "avg1d_s").tap == "fmap"
