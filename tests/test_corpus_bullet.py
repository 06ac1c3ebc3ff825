"""The ``bullet`` env's corpus recorder (its ``EnvSpec.recorder``, through the plugin registry):
first-person frames with the ``highway`` recorder's labels. One tiny corpus (two 6 s videos at 48 px)
serves all of them.
"""

from __future__ import annotations

import json

import av
import numpy as np
import pytest
from offenc_bench_plugins.envs.bullet.look import Appearance
from offenc_bench_plugins.envs.bullet.recorder import RECORDER, record_bullet

from offenc_bench.data.corpus import make_videos, recorders
from offenc_bench.data.sources import open_source
from offenc_bench.plugin_utils import GAP_CAP, VideoPlan

FPS = 10


@pytest.fixture(scope="module")
def bullet_corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("bullet-corpus")
    assert recorders()["bullet"] is RECORDER  # offered by the env plugin's spec, found through the registry
    summary = make_videos(root, hours=12 / 3600, image_size=48, fps=FPS, seed=5, env="bullet", video_seconds=6,
                          progress=False)
    assert summary.videos == 2 and summary.frames == 120
    return root


def test_videos_labels_and_index(bullet_corpus):
    info = json.loads((bullet_corpus / "corpus.json").read_text())
    assert info["env"] == "bullet" and info["frames"] == 120
    default = Appearance().as_dict()
    boxes_seen = 0
    for entry in info["videos"]:
        assert entry["ended"] == "length" and entry["frames"] == 60
        assert entry["appearance"] != default and "fov" in entry["env_options"]
        with av.open(str(bullet_corpus / "videos" / entry["file"])) as container:
            stream = container.streams.video[0]
            assert (stream.frames, stream.width, stream.height) == (60, 48, 48)
        labels = np.load(bullet_corpus / "labels" / f"{entry['name']}.npz")
        assert labels["drivable"].shape == labels["lanes"].shape == (60, 48, 6)
        assert labels["boxes"].dtype == np.float32 and labels["boxes"].shape[::2] == (60, 5)
        classes = labels["boxes"][..., 0]
        assert set(np.unique(classes)) <= {-1.0, 0.0}  # vehicles only: the camera never sees the ego
        boxes_seen += int((classes == 0).sum())
        drivable = np.unpackbits(labels["drivable"], axis=-1, count=48).astype(bool)
        assert drivable[:, 40:].mean() > 0.5 and not drivable[:, :10].any()  # road below, sky above
        # The autopilot keeps to its lane and the ground truth is in range.
        assert np.abs(labels["lateral_offset"]).max() <= entry["env_options"]["lane_width"] / 2 + 1e-4
        assert ((labels["gap_ahead"] >= 0) & (labels["gap_ahead"] <= GAP_CAP)).all()
        assert np.diff(labels["s"]).min() > 0
    assert boxes_seen > 0


def test_labels_match_the_frames(bullet_corpus):
    source = open_source(bullet_corpus)
    video = source.videos[0]
    with av.open(str(video.path)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    labels = np.load(video.labels)
    drivable = np.unpackbits(labels["drivable"], axis=-1, count=48).astype(bool)
    lanes = np.unpackbits(labels["lanes"], axis=-1, count=48).astype(bool)
    brighter = []
    for frame, road, paint in zip(frames, drivable, lanes, strict=True):
        if paint.sum() > 3:
            asphalt = road & ~paint
            brighter.append(frame[paint].mean() > frame[asphalt].mean() + 15)
    assert len(brighter) > 10 and np.mean(brighter) > 0.9  # lane paint is brighter than the asphalt


def test_a_video_is_a_function_of_its_random_stream():
    def first(seed: int):
        plan = VideoPlan("x", 3, 32, FPS, np.random.default_rng(seed))
        records = list(record_bullet(plan))
        return plan, records

    plan_a, a = first(1)
    plan_b, b = first(1)
    plan_c, _ = first(2)
    assert plan_a.meta == plan_b.meta and len(a) == 3
    assert all(np.array_equal(x.frame, y.frame) and x.truth == y.truth for x, y in zip(a, b, strict=True))
    assert plan_c.meta["appearance"] != plan_a.meta["appearance"]
    assert a[0].frame.shape == (32, 32, 3) and a[0].drivable.shape == (32, 32)


def test_the_corpus_records_the_bullet_envs_own_look_for_comparison(bullet_corpus):
    info = json.loads((bullet_corpus / "corpus.json").read_text())
    # the first-person RL look (JSON turns its tuples into lists), not the top-down one
    assert info["rl_appearance"] == json.loads(json.dumps(Appearance().as_dict()))
    assert "camera mount" in info["appearance_note"]


def test_make_videos_names_the_envs_with_recorders_and_exits_2(tmp_path, capsys):
    from offenc_bench.cli import main

    assert main(["make-videos", "--out", str(tmp_path / "c"), "--hours", "0.001", "--env", "carla"]) == 2
    err = capsys.readouterr().err
    assert "env 'carla' offers no corpus recorder" in err and "bullet, highway" in err and "Traceback" not in err
