"""A transfer corpus with a pool of shared looks: videos of one look share appearance and camera mount, so
recognising the look no longer tells two videos apart."""

from __future__ import annotations

import json

import pytest

from offenc_bench.data.corpus import make_videos

MOUNT = ("fov", "camera_height", "camera_pitch")


@pytest.mark.parametrize("env", ["bullet", "highway"])
def test_videos_of_one_look_share_its_appearance_and_mount_and_differ_in_the_rest(tmp_path, env):
    make_videos(tmp_path / "c", 0.01, image_size=32, env=env, video_seconds=5, progress=False, looks=2)
    record = json.loads((tmp_path / "c" / "corpus.json").read_text())
    videos = record["videos"]
    assert record["looks"] == 2 and len(videos) >= 6
    by_look: dict[int, list[dict]] = {}
    for video in videos:
        by_look.setdefault(video["look"], []).append(video)
    assert sorted(by_look) == [0, 1]
    camera = MOUNT if env == "bullet" else ("view_ahead", "view_behind")
    for group in by_look.values():
        assert all(v["appearance"] == group[0]["appearance"] for v in group)
        assert all({k: v["env_options"][k] for k in camera} == {k: group[0]["env_options"][k] for k in camera}
                   for v in group)
        assert len({json.dumps(v["env_options"], sort_keys=True) for v in group}) == len(group)  # own road
    assert by_look[0][0]["appearance"] != by_look[1][0]["appearance"]


def test_looks_must_be_a_positive_count_and_not_in_domain(tmp_path):
    with pytest.raises(ValueError, match="looks must be a positive integer"):
        make_videos(tmp_path / "c", 0.01, image_size=32, env="highway", looks=0, progress=False)
