"""Feature diagnostics: video share of the variance, effective rank, top component, dead units, collapse."""

from __future__ import annotations

import numpy as np
import pytest

from offenc_bench.run.diagnostics import collapse_warnings, feature_diagnostics

VIDEOS = np.repeat(np.arange(10), 20)  # 10 videos of 20 clips


def test_features_that_name_the_video_put_their_variance_between_videos():
    rng = np.random.default_rng(0)
    video_code = rng.normal(size=(10, 16))[VIDEOS]  # one point per video
    within = rng.normal(size=(200, 16))  # what changes inside a video
    assert feature_diagnostics(video_code + 0.01 * within, VIDEOS)["between_video_share"] > 0.99
    road = feature_diagnostics(0.01 * video_code + within, VIDEOS)
    assert road["between_video_share"] < 0.1 and road["within_video_share"] > 0.9
    assert road["videos"] == 10 and road["clips"] == 200 and road["dimensions"] == 16


def test_participation_ratio_and_top_component_tell_a_collapse():
    rng = np.random.default_rng(1)
    spread = feature_diagnostics(rng.normal(size=(200, 8)), VIDEOS)
    assert 6.0 < spread["participation_ratio"] <= 8.0 and spread["top_component_share"] < 0.3
    line = rng.normal(size=(200, 1)) @ rng.normal(size=(1, 8)) + 1e-3 * rng.normal(size=(200, 8))
    collapsed = feature_diagnostics(line, VIDEOS)
    assert collapsed["participation_ratio"] < 1.01 and collapsed["top_component_share"] > 0.99
    warnings = collapse_warnings({"proj": collapsed}, {"proj": spread})
    assert len(warnings) == 2 and "top principal component holds 100%" in warnings[0]
    assert "below the untrained backbone's" in warnings[1]
    assert collapse_warnings({"proj": spread}, {"proj": spread}) == []


def test_dead_units_are_counted_and_left_out_of_the_shares():
    rng = np.random.default_rng(2)
    x = np.concatenate([rng.normal(size=(200, 6)), np.zeros((200, 2))], axis=1)  # two ReLUs never fire
    found = feature_diagnostics(x, VIDEOS)
    assert found["dead_units"] == pytest.approx(0.25)
    assert found["participation_ratio"] == pytest.approx(feature_diagnostics(x[:, :6], VIDEOS)["participation_ratio"])
    constant = feature_diagnostics(np.ones((200, 4)), VIDEOS)
    assert constant["dead_units"] == 1.0 and constant["participation_ratio"] == 0.0
    with pytest.raises(ValueError, match="one video id each"):
        feature_diagnostics(x, VIDEOS[:10])
