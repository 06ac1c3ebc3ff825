"""The README's plugin tutorial, run as a third party would: a distribution with an entry point."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest
import torch

from offenc_bench.plugins import PLUGINS_ENV_VAR, build_registry

README = Path(__file__).resolve().parents[1] / "README.md"


def _readme_block(marker: str) -> str:
    blocks = re.findall(r"```(?:python|toml)\n(.*?)```", README.read_text(), flags=re.S)
    return next(b for b in blocks if marker in b)


def test_readme_encoder_plugin_installs_and_registers(tmp_path, monkeypatch):
    # Lay the distribution out as pip would: the package and a dist-info with its entry points.
    package = tmp_path / "my_encoder"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "plugin.py").write_text(_readme_block("register_encoders"))
    toml = _readme_block("[project.entry-points.offenc_bench]")
    section = toml.split("[project.entry-points.offenc_bench]", 1)[1]
    entry = re.search(r"^(\w+) = \"([\w.]+)\"$", section, flags=re.M)
    dist_info = tmp_path / "my_encoder-0.1.0.dist-info"
    dist_info.mkdir()
    (dist_info / "METADATA").write_text("Metadata-Version: 2.1\nName: my-encoder\nVersion: 0.1.0\n")
    (dist_info / "entry_points.txt").write_text(f"[offenc_bench]\n{entry.group(1)} = {entry.group(2)}\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv(PLUGINS_ENV_VAR, "my-encoder")

    registry = build_registry()
    assert not registry.failures, registry.failures
    registered = registry.entries["encoder"]["tiny"]
    assert (registered.distribution, registered.version) == ("my-encoder", "0.1.0")
    encoder = registry.get("encoder", "tiny").build(channels=16)
    taps = encoder(torch.rand(2, 3, 4, 64, 64))
    assert taps["fmap"].shape == (2, 16, 1, 8, 8) and taps["proj"].shape == (2, 64)
    # the README's plugin keeps the contracts, its spec pickles, and it refuses a bad option in one line
    from offenc_bench.testing import check_encoder

    assert check_encoder(registry.get("encoder", "tiny"), {"channels": 8}) == []
    with pytest.raises(ValueError, match=r"^tiny option 'channels' must be a positive integer, got 0$"):
        registry.get("encoder", "tiny").build(channels=0)

    monkeypatch.setenv(PLUGINS_ENV_VAR, "")  # built-ins only: the third party is not loaded
    assert "tiny" not in build_registry().names("encoder")
    sys.modules.pop("my_encoder.plugin", None)
    sys.modules.pop("my_encoder", None)
