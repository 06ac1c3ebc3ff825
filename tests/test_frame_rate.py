"""One time scale: pretraining and probe clips take the env's frame interval (data/frame_rate.py, validate)."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from offenc_bench.contracts import RewardCoefficients
from offenc_bench.data.frame_rate import clip_stride, env_frame_interval, frame_stride, source_fps
from offenc_bench.data.sources import Video, VideoSource
from offenc_bench.plugins import get_registry
from offenc_bench.run.preflight import check_suite
from offenc_bench.run.pretraining import plan_suite_pretraining
from offenc_bench.suite.errors import SuiteError
from offenc_bench.suite.load import load_suite


def source(*rates: float | None) -> VideoSource:
    videos = [Video(f"v{i}.mp4", Path(f"v{i}.mp4"), 100, fps, 64, 64) for i, fps in enumerate(rates)]
    return VideoSource(Path("data/videos"), "videos", videos)


def test_stride_is_the_frame_interval_in_frames():
    assert frame_stride(10, 0.1, "corpus") == 1
    assert frame_stride(30, 0.1, "bdd100k") == 3  # BDD100K's 30 fps video on a 10 Hz env
    assert frame_stride(29.97, 0.1001001, "ntsc") == 3
    with pytest.raises(ValueError, match=r"corpus: frames are 0.1 s apart, and a frame interval of 0.15 s is 1.5 "
                                         r"frames, not a whole number.*multiple of 0.1 s \(0.1, 0.2, 0.3"):
        frame_stride(10, 0.15, "corpus")


def test_clip_stride_reads_the_videos_frame_rate():
    assert clip_stride(source(10, 10), 0.2) == 2
    assert clip_stride(source(10), None) == 1  # the envs' default step, 0.1 s
    assert clip_stride(source(10), None, stride=3) == 3  # a stride alone is taken as given
    with pytest.raises(ValueError, match="stride 2 gives clips 0.2 s apart.*the frame interval is 0.1 s"):
        clip_stride(source(10), 0.1, stride=2)
    with pytest.raises(ValueError, match="different frame rates"):
        source_fps(source(10, 30))
    with pytest.raises(ValueError, match="frame folders have no frame rate.*set `stride`"):
        clip_stride(source(None), 0.1)
    with pytest.warns(UserWarning, match="stride 1"):
        assert clip_stride(source(None), None) == 1


def test_env_frame_interval_is_one_over_render_fps():
    assert env_frame_interval({"render_fps": 1 / 0.05}) == pytest.approx(0.05)
    with pytest.raises(ValueError, match="must set metadata\\['render_fps'\\]"):
        env_frame_interval({})


def test_every_env_plugin_says_its_step():
    registry = get_registry()
    from offenc_bench.suite.routes import load_routes, packaged_route_file

    route = load_routes(packaged_route_file("routes_training.xml"))["31"]
    for name, dt in (("highway", 0.05), ("bullet", 0.2)):
        env = registry.get("env", name).make(routes=[route], max_steps=10, reward=RewardCoefficients(),
                                             image_size=32, dt=dt)
        assert env_frame_interval(env.metadata) == pytest.approx(dt), name
        env.close()


SUITE = textwrap.dedent(
    """\
    suite: timescale
    routes: {file: routes_training.xml, ids: ["31"]}
    env: {name: highway, options: {image_size: 32, dt: 0.15}}
    corpus: {dir: corpus, hours: 0.01, image_size: 32, video_seconds: 6}
    encoders:
      - {name: vae, options: {width: 8}, pretrain: {data: corpus, steps: 2, batch_size: 2}}
    heads: [avg1d_s]
    seeds: [0]
    num_envs: 1
    budget: {episodes: 1}
    """
)


def test_validate_refuses_a_corpus_off_the_envs_time_scale(tmp_path):
    path = tmp_path / "suite.yaml"
    path.write_text(SUITE)
    registry = get_registry()
    with pytest.raises(SuiteError, match=r"suite.yaml:4: corpus.fps: the corpus \(10 fps\) for env 'highway' \(one "
                                         r"step every 0.15 s\): .*1.5 frames, not a whole number"):
        check_suite(load_suite(path, registry=registry), registry)


def test_validate_refuses_a_pretraining_frame_interval_other_than_the_envs(tmp_path):
    path = tmp_path / "suite.yaml"
    path.write_text(SUITE.replace("dt: 0.15", "dt: 0.1").replace("batch_size: 2}", "batch_size: 2, frame_interval: 0.2}"))
    registry = get_registry()
    with pytest.raises(SuiteError, match=r"suite.yaml:6: encoders\[0\].pretrain.frame_interval: 0.2 s, but the env "
                                         r"'highway' steps every 0.1 s.*remove frame_interval"):
        plan_suite_pretraining(load_suite(path, registry=registry), registry)
