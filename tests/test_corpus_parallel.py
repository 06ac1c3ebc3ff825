"""A corpus rendered in parallel (``make_videos(render_many=...)``, what the Ray executor does) is the
corpus rendered in turn, byte for byte, the last video cut to what is left included."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from offenc_bench.data.corpus import RenderedVideo, VideoJob, make_videos, render_video


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("env", ["highway", "bullet"])
def test_a_parallel_render_is_the_serial_render_byte_for_byte(tmp_path, env):
    jobs_seen: list[VideoJob] = []
    pool = ThreadPoolExecutor(2)

    def render_many(jobs: list[VideoJob]) -> list[RenderedVideo]:
        jobs_seen.extend(jobs)
        return list(pool.map(render_video, jobs))

    # 0.0115 h at 10 fps: 414 frames, six 60-frame videos and a last one cut to the 54 left
    settings = dict(image_size=32, env=env, video_seconds=6, progress=False, looks=2, seed=5)
    serial = make_videos(tmp_path / "serial", 0.0115, **settings)
    parallel = make_videos(tmp_path / "parallel", 0.0115, render_many=render_many, render_parallel=4, **settings)
    assert (serial.videos, serial.frames) == (parallel.videos, parallel.frames)
    assert serial.frames == 414
    assert _files(tmp_path / "serial") == _files(tmp_path / "parallel")
    # waves of four full videos rendered ahead, then the last one again, cut to what was left
    *ahead, last = jobs_seen
    assert [(j.index, j.frames) for j in ahead] == [(i, 60) for i in range(len(ahead))] and len(ahead) % 4 == 0
    assert last.frames < 60 and last.index < len(ahead)
    record = json.loads((tmp_path / "parallel" / "corpus.json").read_text())
    assert record["videos"][-1]["name"] == last.name and record["videos"][-1]["frames"] == last.frames
    # nothing of the videos rendered ahead and not needed is left
    kept = {v["name"] for v in record["videos"]}
    assert {p.stem for p in (tmp_path / "parallel").rglob("*.mp4")} == kept
