"""Feature diagnostics: video share of the variance, effective rank, top component, dead units, collapse."""

from __future__ import annotations

import numpy as np
import pytest

from offenc_bench.results.diagnostics import collapse_warnings
from offenc_bench.run.probe.diagnostics import feature_diagnostics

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


def test_the_report_table_flags_a_collapsed_checkpoint_against_the_untrained_backbone():
    from types import SimpleNamespace

    from offenc_bench.report.diagnostics_table import diagnostics_markdown, diagnostics_rows

    rng = np.random.default_rng(3)
    spread = feature_diagnostics(rng.normal(size=(200, 8)), VIDEOS)
    line = feature_diagnostics(rng.normal(size=(200, 1)) @ rng.normal(size=(1, 8)), VIDEOS)
    untrained = {"untrained": {"diagnostics": {"proj": spread}}}

    def run(diagnostics, kind=None, checkpoint=None):
        probe = {"r2": {}, "diagnostics": {"proj": diagnostics}, "references": untrained}
        if kind:  # an in-domain probe carries the transfer one under "transfer"
            probe = {**probe, "kind": kind, "transfer": {**probe, "diagnostics": {"proj": spread}}}
        return SimpleNamespace(probe=probe, data={"provenance": {"encoder_checkpoint": checkpoint}})

    entries = [SimpleNamespace(suite="s", encoder="byol", runs=[run(line, "in_domain", "byol-1")]),
               SimpleNamespace(suite="s", encoder="random", runs=[run(spread)]),
               SimpleNamespace(suite="s", encoder="untrained-line", runs=[run(line)])]
    rows = diagnostics_rows(entries)
    assert [(r["clips"], r["encoder"]) for r in rows] == [("in-domain", "byol"), ("transfer", "byol"),
                                                          ("transfer", "random"), ("transfer", "untrained-line")]
    assert rows[0]["collapse"] and not rows[1]["collapse"] and not rows[2]["collapse"]
    assert not rows[3]["collapse"]  # no checkpoint: an untrained encoder is the floor, not a collapse
    text = "\n".join(diagnostics_markdown(rows))
    assert text.count("COLLAPSED") == 2  # the caption's rule, and byol's in-domain row
    assert rows[0]["untrained_participation_ratio"] == pytest.approx(spread["participation_ratio"])
