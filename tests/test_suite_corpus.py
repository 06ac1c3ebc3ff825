"""A suite's ``corpus:`` block: validate without it, render it once, refuse a corpus rendered otherwise."""

from __future__ import annotations

import json

import numpy as np
import pytest

from offenc_bench.cli import main
from offenc_bench.plugins import get_registry
from offenc_bench.run.preflight import check_suite
from offenc_bench.run.pretraining import plan_suite_pretraining
from offenc_bench.run.probe.linear import cv_folds
from offenc_bench.suite.errors import SuiteError
from offenc_bench.suite.load import load_suite
from offenc_bench.suite.corpus import corpus_is_rendered, ensure_corpus

SUITE = """\
suite: corpus-test
routes: {{file: routes_training.xml, ids: ["31"]}}
env: {{name: highway, options: {{image_size: 32}}}}
corpus: {{dir: videos, hours: 0.005, image_size: 32, video_seconds: 6}}
encoders:
  - {{name: random, options: {{width: 8}}}}
  - {{name: vae, options: {{width: 8}}, pretrain: {{data: videos, {pretrain}}}}}
heads: [avg1d_s]
probe: {{data: videos, clips: 16}}
seeds: [0]
num_envs: 2
budget: {{env_steps: 128}}
"""


def write_suite(tmp_path, pretrain: str = "steps: 2, batch_size: 4, num_workers: 0"):
    path = tmp_path / "suite.yaml"
    path.write_text(SUITE.format(pretrain=pretrain))
    return path


def test_validate_checks_everything_but_the_data_before_the_corpus_is_rendered(tmp_path, capsys):
    path = write_suite(tmp_path)
    suite = load_suite(path, registry=get_registry())
    assert not corpus_is_rendered(suite)
    assert plan_suite_pretraining(suite, get_registry()) == {}  # nothing to plan against yet
    found = check_suite(suite, get_registry())
    assert found["pretrain"]["vae"]["videos"] is None and found["pretrain"]["vae"]["steps"] == 2
    assert main(["validate", str(path)]) == 0
    assert "not rendered yet: `run` renders it first" in capsys.readouterr().out
    assert not (tmp_path / "videos").exists()  # validate renders nothing


def test_a_bad_pretrain_option_fails_even_while_the_corpus_is_missing(tmp_path):
    suite = load_suite(write_suite(tmp_path, "stpes: 2"), registry=get_registry())
    with pytest.raises(SuiteError, match=r"suite.yaml:7: encoders\[1\]\.pretrain\.stpes: .*did you mean 'steps'"):
        plan_suite_pretraining(suite, get_registry())


def test_the_corpus_is_rendered_once_then_reused(tmp_path):
    suite = load_suite(write_suite(tmp_path), registry=get_registry())
    folder = ensure_corpus(suite, progress=False)
    record = json.loads((folder / "corpus.json").read_text())
    assert (record["hours_requested"], record["image_size"], record["video_seconds"]) == (0.005, 32, 6)
    assert len(record["videos"]) == 3 and [v["split"] for v in record["videos"]].count("val") == 1
    stamp = (folder / "corpus.json").stat().st_mtime_ns
    assert corpus_is_rendered(suite)
    assert ensure_corpus(suite, progress=False) == folder
    assert (folder / "corpus.json").stat().st_mtime_ns == stamp  # not rendered again
    plans = plan_suite_pretraining(suite, get_registry())  # now the data is there to plan against
    assert plans[1].data == folder and len(plans[1].source) == 3


def test_a_corpus_rendered_with_other_settings_is_refused(tmp_path):
    path = write_suite(tmp_path)
    ensure_corpus(load_suite(path, registry=get_registry()), progress=False)
    other = load_suite(path, ["corpus.hours=0.01"], registry=get_registry())
    with pytest.raises(SuiteError, match=r"suite.yaml \(--set corpus\.hours\): corpus\.hours: .*videos holds a corpus rendered with "
                                         r"hours 0\.005 \(corpus\.json\), not 0\.01; delete the folder"):
        ensure_corpus(other, progress=False)


def test_an_interrupted_render_is_redone(tmp_path):
    suite = load_suite(write_suite(tmp_path), registry=get_registry())
    (tmp_path / "videos" / "videos").mkdir(parents=True)  # what a killed make-videos leaves: no corpus.json
    (tmp_path / "videos" / "videos" / "highway-00000.mp4").write_bytes(b"half a video")
    folder = ensure_corpus(suite, progress=False)
    assert corpus_is_rendered(suite)
    assert len(list((folder / "videos").glob("*.mp4"))) == 3


def test_corpus_fields_are_range_checked_with_the_line(tmp_path):
    path = write_suite(tmp_path)
    with pytest.raises(SuiteError, match=r"suite.yaml \(--set corpus\.image_size\): corpus\.image_size: .*multiple of 2"):
        load_suite(path, ["corpus.image_size=33"])  # given on the command line: blamed on the --set
    path.write_text(path.read_text().replace("hours: 0.005, image_size: 32", "hours: 0.005, image_size: 33"))
    with pytest.raises(SuiteError, match=r"suite.yaml:4: corpus\.image_size: .*multiple of 2"):
        load_suite(path)  # written in the file: blamed on its line


def test_probe_folds_keep_each_video_whole():
    groups = np.array([3, 3, 1, 1, 1, 7, 7, 9, 9, 9, 4, 4])
    masks = cv_folds(len(groups), groups, folds=3)
    assert len(masks) == 3 and np.all(np.sum(masks, axis=0) == 1)  # every sample held out exactly once
    for held in masks:
        assert not set(groups[held]) & set(groups[~held])  # no video on both sides of a fold
    # one video only: contiguous blocks instead
    assert [m.nonzero()[0].tolist() for m in cv_folds(6, np.zeros(6), folds=3)] == [[0, 1], [2, 3], [4, 5]]
