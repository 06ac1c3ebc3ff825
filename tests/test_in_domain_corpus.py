"""In-domain corpora (``corpus: {in_domain: true}``): recorded by the suite's own RL env, in its options,
look and routes, beside a transfer corpus whose every video has a look of its own."""

from __future__ import annotations

import json

import numpy as np
import pytest

from offenc_bench.cli import main
from offenc_bench.data.corpus import make_videos
from offenc_bench.data.recording import InDomain
from offenc_bench.plugin_utils import packaged_route_file
from offenc_bench.plugins import get_registry
from offenc_bench.run.preflight import check_suite
from offenc_bench.suite.errors import SuiteError
from offenc_bench.suite.load import load_suite
from offenc_bench.suite.corpus import block_is_rendered, corpus_is_rendered, ensure_corpus

SUITE = """\
suite: in-domain-test
routes: {{file: routes_training.xml, ids: ["31", "35"]}}
env: {{name: highway, options: {{image_size: 32, lanes: 2}}}}
corpus:
  - {{dir: transfer, hours: 0.004, image_size: 32, video_seconds: 5}}
  - {{dir: own, hours: 0.004, image_size: {size}, video_seconds: 5, in_domain: true{extra}}}
encoders:
  - {{name: random, options: {{width: 8}}}}
heads: [avg1d_s]
seeds: [0]
num_envs: 2
budget: {{env_steps: 128}}
"""


def write_suite(tmp_path, size: int = 32, extra: str = ""):
    path = tmp_path / "suite.yaml"
    path.write_text(SUITE.format(size=size, extra=extra))
    return path


def test_an_in_domain_corpus_is_the_rl_envs_own_setting(tmp_path):
    setting = InDomain({"image_size": 32, "lanes": 2}, str(packaged_route_file()), ("31", "35"))
    make_videos(tmp_path / "own", 0.004, image_size=32, env="highway", video_seconds=5, progress=False,
                in_domain=setting)
    make_videos(tmp_path / "transfer", 0.004, image_size=32, env="highway", video_seconds=5, progress=False)
    own = json.loads((tmp_path / "own" / "corpus.json").read_text())
    transfer = json.loads((tmp_path / "transfer" / "corpus.json").read_text())
    assert own["in_domain"]["route_ids"] == ["31", "35"] and own["in_domain"]["route_file"] == "routes_training.xml"
    assert len(own["in_domain"]["route_file_sha256"]) == 64  # the routes by content, not by a machine's path
    assert "in_domain" not in transfer
    for video in own["videos"]:
        assert video["route_file"] == "routes_training.xml" and video["route_id"] in ("31", "35")
        assert video["appearance"] is None and video["biome"] is None  # the RL env's own look
        assert video["env_options"] == {"image_size": 32, "lanes": 2, "dt": 0.1}
    assert all(v["appearance"] is not None and "lanes" in v["env_options"] for v in transfer["videos"])
    with np.load(tmp_path / "own" / "labels" / f"{own['videos'][0]['name']}.npz") as labels:
        curvature = labels["curvature_ahead"]  # the oracle regresses what the state control reads
        assert curvature.shape == (own["videos"][0]["frames"],) and np.isfinite(curvature).all()


def test_an_in_domain_plan_with_another_frame_size_is_refused(tmp_path):
    setting = InDomain({"image_size": 64}, str(packaged_route_file()), ("31",))
    with pytest.raises(ValueError, match="env option image_size is 64, the corpus' 32"):
        make_videos(tmp_path / "own", 0.004, image_size=32, env="highway", video_seconds=5, progress=False,
                    in_domain=setting)


def test_a_suite_renders_both_corpora_and_refuses_a_transfer_corpus_as_in_domain(tmp_path):
    path = write_suite(tmp_path)
    suite = load_suite(path, registry=get_registry())
    assert [b.env for b in suite.config.corpora] == ["highway", "highway"]  # in_domain: the suite's env
    ensure_corpus(suite, progress=False)
    assert corpus_is_rendered(suite)
    assert json.loads((tmp_path / "own" / "corpus.json").read_text())["in_domain"]["env_options"] == {
        "image_size": 32, "lanes": 2}
    (tmp_path / "own").rename(tmp_path / "spare")
    (tmp_path / "transfer").rename(tmp_path / "own")  # a transfer corpus where the in-domain one should be
    moved = load_suite(path, registry=get_registry())
    assert not block_is_rendered(moved, 0)  # the transfer folder is gone: to be rendered
    with pytest.raises(SuiteError, match=r"suite.yaml:6: corpus\[1\]\.in_domain: .* recorded with in_domain None"):
        block_is_rendered(moved, 1)


def test_changed_env_options_make_the_in_domain_corpus_stale(tmp_path):
    path = write_suite(tmp_path)
    ensure_corpus(load_suite(path, registry=get_registry()), progress=False)
    changed = load_suite(path, ["env.options.lanes=3"], registry=get_registry())
    with pytest.raises(SuiteError, match="in the suite's own env with its current env options"):
        corpus_is_rendered(changed)


def test_validate_names_the_in_domain_fields_that_cannot_match_the_env(tmp_path, capsys):
    suite = load_suite(write_suite(tmp_path, size=48), registry=get_registry())
    with pytest.raises(SuiteError, match=r"corpus\[1\]\.image_size: an in_domain corpus records the env's own "
                                         r"frames: image_size must be 32"):
        check_suite(suite, get_registry())
    with pytest.raises(SuiteError, match=r"corpus\[1\]\.fps: an in_domain corpus records one frame per env step"):
        check_suite(load_suite(write_suite(tmp_path, extra=", fps: 20"), registry=get_registry()), get_registry())
    assert main(["validate", str(write_suite(tmp_path, extra=", env: bullet"))]) == 2
    assert "an in_domain corpus is recorded by the suite's env 'highway', not 'bullet'" in capsys.readouterr().err
