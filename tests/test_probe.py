"""The linear probe's statistics: recovers linear structure, reports none where there is none, says how
sure it is (intervals over held-out videos), flags penalties at the grid's edge, and sits between its two
reference rows."""

import numpy as np
import pytest
import torch
from probe_synthetic import synthetic_batches, synthetic_probe

from offenc_bench.run.probe.linear import (
    PROBE_TARGETS,
    RIDGES,
    ProbeWarning,
    bootstrap_r2,
    encode,
    linear_probe,
    probe_features,
    r2,
    ridge_path,
    run_probe,
    score_taps,
)


def test_recovers_a_linear_target_on_held_out_data():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 20))
    y = np.column_stack([x @ rng.normal(size=20), np.sin(x[:, 0])]) + 0.01 * rng.normal(size=(400, 2))
    fit = linear_probe(x[:300], y[:300], x[300:], y[300:])
    assert fit.r2[0] > 0.99  # linear in the features
    assert 0.3 < fit.r2[1] < 0.95  # only partly linear
    assert (fit.ridges > 0).all()


def test_a_unit_nearly_constant_in_training_that_swings_on_held_out_clips_does_not_wreck_the_score():
    """A unit almost dead on the training clips (1e-6 of a unit's spread, but in step with the target)
    that takes large values on an unseen video: clipped to its training range, not extrapolated."""
    rng = np.random.default_rng(3)
    x = rng.normal(size=(500, 10))
    y = (x @ rng.normal(size=10))[:, None] + 0.3 * rng.normal(size=(500, 1))
    nearly_dead = 1e-6 * (y[:, 0] + 0.1 * rng.normal(size=500))
    nearly_dead[400:] += 1.0  # the held-out video: a million training spreads away
    features = np.column_stack([x, nearly_dead])
    fit = linear_probe(features[:400], y[:400], features[400:], y[400:])
    clean = linear_probe(x[:400], y[:400], x[400:], y[400:])
    assert fit.r2[0] > 0.8 and fit.r2[0] > clean.r2[0] - 0.1, (fit.r2, clean.r2)


def test_unrelated_features_score_near_zero():
    rng = np.random.default_rng(1)
    fit = linear_probe(rng.normal(size=(300, 50)), rng.normal(size=(300, 1)),
                       rng.normal(size=(200, 50)), rng.normal(size=(200, 1)))
    assert fit.r2[0] < 0.05


def test_the_svd_ridge_path_equals_the_closed_form():
    rng = np.random.default_rng(2)
    for samples, features in ((20, 50), (50, 20)):  # more features than samples, and fewer
        x, y = rng.normal(size=(samples, features)), rng.normal(size=(samples, 2))
        test = rng.normal(size=(5, features))
        fits = [test @ np.linalg.solve(x.T @ x + ridge * samples * np.eye(features), x.T @ y)
                for ridge in (0.1, 10.0)]
        assert np.allclose(ridge_path(x, y, test, [0.1, 10.0]), fits)


def test_r2_reference_values():
    y = np.array([[1.0], [2.0], [3.0]])
    assert r2(y, y)[0] == 1.0 and r2(y, np.full_like(y, 2.0))[0] == 0.0


def test_encode_concatenates_batches_per_tap():
    class Tiny(torch.nn.Module):
        def forward(self, clips):
            return {"fmap": clips[:, :2, :, ::8, ::8], "proj": clips.mean(dim=(2, 3, 4))}

    features = encode(Tiny(), [torch.rand(3, 3, 4, 16, 16), torch.rand(2, 3, 4, 16, 16)])
    assert features["proj"].shape == (5, 3) and features["fmap"].shape == (5, 2 * 2 * 2)


def test_an_encoder_without_proj_is_probed_on_fmap_alone():
    features = probe_features({"fmap": torch.rand(3, 4, 1, 2, 2)})
    assert list(features) == ["fmap"] and features["fmap"].shape == (3, 16)


@pytest.mark.parametrize("n", [10, 40])
def test_probe_runs_with_few_samples(n):
    rng = np.random.default_rng(n)
    x = rng.normal(size=(n, 64))
    fit = linear_probe(x, x[:, :1], x, x[:, :1])
    if n == 10:  # folds of 2 samples cannot show that any penalty beats the mean: the mean predictor, flagged
        assert np.isfinite(fit.r2[0]) and fit.ridges[0] == max(RIDGES)
    else:
        assert fit.r2[0] > 0.9


@pytest.fixture(scope="module")
def synthetic():
    return synthetic_probe()


def _random_encoder():
    from offenc_bench_plugins.encoders.random import build

    return build(width=8)


def test_a_random_resnet_reads_the_lateral_offset_better_than_the_training_mean(synthetic):
    probe = run_probe(_random_encoder(), "synthetic", 0, 32, probe=synthetic)
    low, high = probe["ci"]["fmap"]["lateral_offset"]
    assert probe["r2"]["fmap"]["lateral_offset"] > 0.1 and low > 0.0  # the interval excludes the mean's 0
    assert probe["videos"] == {"train": 40, "val": 20} and probe["units"]["lateral_offset"] == "px"


def test_the_supervised_reference_beats_random_features_and_raw_pixels(synthetic):
    from offenc_bench.run.probe.references import reference_probes

    references = reference_probes("synthetic", synthetic, width=8, image_size=32, steps=80,
                                  batches=synthetic_batches())
    random = run_probe(_random_encoder(), "synthetic", 0, 32, probe=synthetic)["r2"]["fmap"]
    supervised, pixels = references["supervised"]["r2"]["fmap"], references["pixels"]["r2"]["pixels"]
    # the stripe is lighter than the ground in some videos and darker in others: no linear map of the
    # pixels finds it, random ReLU features a little, features trained on the target well
    assert supervised["lateral_offset"] > max(random["lateral_offset"], pixels["lateral_offset"]) + 0.3
    visible = ("lateral_offset", "heading_error", "gap_ahead")
    assert np.mean([supervised[t] for t in visible]) > np.mean([random[t] for t in visible])
    assert set(references["pixels"]["ci"]["pixels"]) == set(PROBE_TARGETS)


def test_zero_supervised_steps_leave_the_pixel_reference_alone(synthetic):
    from offenc_bench.run.probe.references import reference_probes

    def no_batches():
        raise AssertionError("nothing is trained with steps=0")
        yield

    references = reference_probes("synthetic", synthetic, width=8, image_size=32, steps=0, batches=no_batches())
    assert set(references) == {"pixels", "untrained"} and set(references["pixels"]["r2"]) == {"pixels"}
    untrained = references["untrained"]["diagnostics"]  # the floor of the collapse test, on the same clips
    assert set(untrained) == {"fmap", "proj"} and untrained["fmap"]["clips"] == len(synthetic.train_y) + len(
        synthetic.test_y)


def noise_target_data():
    """Features with three linear targets and a pure-noise road_offset; 30 train and 10 test videos."""
    rng = np.random.default_rng(3)
    videos = np.repeat(np.arange(40), 10)
    x = rng.normal(size=(400, 30))
    signal = x[:, :3] @ rng.normal(size=(3, 3))
    y = np.column_stack([signal + 0.5 * rng.normal(size=(400, 3)), rng.normal(size=400)])  # road_offset: noise
    train, test = videos < 30, videos >= 30
    return x, y, videos, train, test


def test_a_pure_noise_target_is_flagged_at_the_edge_of_the_grid():
    x, y, videos, train, test = noise_target_data()
    with pytest.warns(ProbeWarning, match="probe of a test: the ridge strength is the largest of the grid for "
                                          "x: road_offset; z: road_offset: the probe predicts about the training mean") as seen:
        out = score_taps("a test", {"x": x[train], "z": x[train]}, y[train], {"x": x[test], "z": x[test]}, y[test],
                         videos[train], videos[test])
    assert len([w for w in seen if issubclass(w.category, ProbeWarning)]) == 1  # one line for both taps
    assert out["ridge_at_edge"]["x"] == {"road_offset": "largest"}
    assert out["ridges"]["x"]["road_offset"] == max(RIDGES) and out["r2"]["x"]["ridge"] == max(RIDGES)
    assert all(out["ridges"]["x"][t] < max(RIDGES) for t in ("lateral_offset", "heading_error", "gap_ahead"))
    assert abs(out["r2"]["x"]["road_offset"]) < 0.05 and out["r2"]["x"]["lateral_offset"] > 0.5


def test_a_target_the_suite_does_not_count_stays_in_the_table_but_out_of_the_summary(recwarn):
    x, y, videos, train, test = noise_target_data()
    counted = ["lateral_offset", "heading_error", "gap_ahead"]
    out = score_taps("a test", {"x": x[train]}, y[train], {"x": x[test]}, y[test], videos[train], videos[test],
                     counted=counted)
    assert not [w for w in recwarn if issubclass(w.category, ProbeWarning)]  # the noise target is not counted
    assert out["targets"] == counted and out["ridge_at_edge"]["x"] == {"road_offset": "largest"}
    assert out["r2"]["x"]["ridge"] < max(RIDGES)  # the largest penalty of the counted targets
    assert set(out["r2"]["x"]) == set(PROBE_TARGETS) | {"ridge"}  # every target is still reported

    from offenc_bench.report.aggregate import probe_values

    values = probe_values(out)
    assert values["x"] == pytest.approx(np.mean([out["r2"]["x"][t] for t in counted]))
    assert "x.road_offset" not in values and values["x.road_offset.mean"] == 1.0  # the mean predictor's
    assert values["x.mean"] == 0  # not counted, so the tap's mean holds no mean-predicted target


def test_probe_targets_must_be_known_and_distinct():
    from offenc_bench.suite.schema import ProbeConfig

    assert ProbeConfig(data="d", targets=["lateral_offset"]).targets == ["lateral_offset"]
    for bad in (["lateral"], ["heading_error", "heading_error"], []):
        with pytest.raises(ValueError):
            ProbeConfig(data="d", targets=bad)


def test_the_bootstrap_interval_holds_the_estimate_and_resamples_videos_not_clips():
    rng = np.random.default_rng(4)
    videos = np.repeat(np.arange(20), 5)
    y = rng.normal(size=(100, 2)) + rng.normal(size=(20, 2))[videos]  # clips of a video alike
    prediction = y + rng.normal(size=(100, 2)) * [0.5, 1.0]
    point = r2(y, prediction)
    low, high = bootstrap_r2(y, prediction, videos)
    assert (low < point).all() and (point < high).all()
    assert np.array_equal(bootstrap_r2(y, prediction, videos)[0], low)  # seeded
    # a video counts once however many clips it has: four copies of every clip change nothing (a bootstrap
    # over clips would narrow the interval by half)
    copies = bootstrap_r2(np.repeat(y, 4, 0), np.repeat(prediction, 4, 0), np.repeat(videos, 4))
    assert np.allclose(copies, (low, high))
    with pytest.raises(ValueError, match="two held-out videos"):
        bootstrap_r2(y, prediction, np.zeros(100))


def test_suite_probe_block_writes_r2_into_the_result(tmp_path, capsys):
    import json
    import textwrap

    from offenc_bench.cli import main
    from offenc_bench.data.corpus import make_videos

    make_videos(tmp_path / "corpus", hours=0.012, image_size=32, video_seconds=5, progress=False)
    suite = tmp_path / "probe.yaml"
    suite.write_text(textwrap.dedent("""\
        suite: probe-tiny
        routes: {file: routes_training.xml, ids: ["31"]}
        env: {name: highway, options: {image_size: 32, dt: 0.2}}
        episode: {max_steps: 20}
        encoders: [{name: random, options: {width: 8}}]
        heads: [avg1d_s, pro1d_s]
        algorithm: {name: ppo, options: {num_steps_per_env: 8}}
        seeds: [0]
        num_envs: 2
        budget: {episodes: 1}
        evaluation: {max_steps: 20}
        probe: {data: corpus, clips: 64, supervised_steps: 3}
        """))
    assert main(["run", str(suite), "--out", str(tmp_path / "out")]) == 0
    results = [json.loads(f.read_text()) for f in (tmp_path / "out" / "probe-tiny").glob("*/result.json")]
    by_head = {r["head"]: r["probe"] for r in results}
    # each run probes the tap its head reads; a frozen encoder's probe of a tap is computed once and cached
    assert {head: set(p["r2"]) for head, p in by_head.items()} == {"avg1d_s": {"fmap"}, "pro1d_s": {"proj"}}
    assert sorted(f.name.split("-")[1] for f in (tmp_path / "out" / "probes").glob("random-*.json")) == [
        "fmap", "proj"]
    assert len(list((tmp_path / "out" / "probes").glob("references-*.json"))) == 1  # per corpus, size, width
    assert by_head["avg1d_s"]["references"] == by_head["pro1d_s"]["references"]
    probe = {**by_head["avg1d_s"], "r2": {**by_head["avg1d_s"]["r2"], **by_head["pro1d_s"]["r2"]},
             "ci": {**by_head["avg1d_s"]["ci"], **by_head["pro1d_s"]["ci"]},
             "ridge_at_edge": {**by_head["avg1d_s"]["ridge_at_edge"], **by_head["pro1d_s"]["ridge_at_edge"]}}
    assert probe["clips"] == {"train": 64, "val": 16} and probe["videos"]["val"] >= 2
    assert probe["stride"] == 2  # the env steps every 0.2 s, the corpus has 10 fps: one time scale
    assert probe["units"] == dict.fromkeys(PROBE_TARGETS, "px")  # the top-down view: all in pixels
    for tap, scores in probe["r2"].items():
        assert set(PROBE_TARGETS) | {"ridge"} == set(scores) and scores["ridge"] in RIDGES
        assert all(np.isfinite(scores[t]) and scores[t] <= 1.0 for t in PROBE_TARGETS)
        assert all(ci is None or ci[0] <= ci[1] for ci in probe["ci"][tap].values())
    references = probe["references"]
    assert set(references["pixels"]["r2"]) == {"pixels"} and set(references["supervised"]["r2"]) == {"fmap"}
    assert references["supervised"]["width"] == 8 and references["supervised"]["steps"] == 3
    # the report's probe table: the encoder between its two reference rows, edges of the grid marked
    report = (tmp_path / "out" / "report" / "leaderboard.md").read_text()
    table = report[report.index("## Linear probe"):report.index("## Feature diagnostics")]
    diagnostics = report[report.index("## Feature diagnostics"):report.index("## Rules")]
    assert "| probe-tiny | transfer | random | proj |" in diagnostics  # every tap of the encoder, not only the probed one
    rows = [line.split(" | ")[0].lstrip("| ") for line in table.splitlines() if line.startswith("| ")][1:]
    assert rows == ["*supervised (reference)*", "random", "random", "*pixels (reference)*"]
    edges = [(tap, t) for tap, targets in probe["ridge_at_edge"].items() for t in targets]
    assert table.count("| mean") + table.count("(ridge min)") >= len(edges)  # the mean predictor: "mean"
    # a damaged cache (cut short, or a value changed on disk) is set aside with a warning and computed again
    import shutil

    probes = tmp_path / "out" / "probes"
    [references_file] = probes.glob("references-*.json")
    references_file.write_text(references_file.read_text()[:100])
    [fmap_file] = probes.glob("random-fmap-*.json")
    cached = json.loads(fmap_file.read_text())
    cached["content"]["r2"]["fmap"]["lateral_offset"] = 0.99
    fmap_file.write_text(json.dumps(cached))
    for run in (tmp_path / "out" / "probe-tiny").glob("random-avg1d_s-*"):
        shutil.rmtree(run)
    capsys.readouterr()
    assert main(["run", str(suite), "--out", str(tmp_path / "out")]) == 0
    damaged = [line for line in capsys.readouterr().err.splitlines() if "is damaged" in line]
    assert len(damaged) == 2 and all(m.startswith("warning: the cached probe") and "computing it again" in m
                                     for m in damaged)
    assert (probes / (references_file.name + ".damaged")).is_file() and (probes / (fmap_file.name + ".damaged")).is_file()
    [again] = [json.loads(f.read_text()) for f in (tmp_path / "out" / "probe-tiny").glob("random-avg1d_s-*/result.json")]
    assert again["probe"]["r2"] == by_head["avg1d_s"]["r2"] and again["probe"]["references"] == references


def test_a_missing_probe_corpus_fails_validation(tmp_path, capsys):
    from offenc_bench.cli import main

    suite = tmp_path / "s.yaml"
    suite.write_text(
        'suite: p\nroutes: {file: routes_training.xml, ids: ["31"]}\nenv: {name: highway, options: {image_size: 32}}\n'
        "encoders: [{name: random, options: {width: 8}}]\nheads: [avg1d_s]\nseeds: [0]\nbudget: {episodes: 1}\n"
        "probe: {data: nowhere}\n")
    assert main(["validate", str(suite)]) == 2
    err = capsys.readouterr().err
    assert "probe.data" in err and "make-videos" in err


def test_the_probe_table_puts_encoders_between_the_references_and_marks_grid_edges():
    from types import SimpleNamespace

    from offenc_bench.report.probe_table import probe_markdown, probe_rows

    def scores(value, ridge=1.0):
        return {"ridge": ridge, "lateral_offset": value, "heading_error": value}

    reference = {"r2": {"fmap": scores(0.9)}, "ridge_at_edge": {"fmap": {}},
                 "ci": {"fmap": {"lateral_offset": [0.8, 0.95], "heading_error": None}}}
    new = {"r2": {"fmap": scores(0.4, 1e4)}, "ridge_at_edge": {"fmap": {"heading_error": "largest"}},
           "ci": {"fmap": {"lateral_offset": [0.2, 0.5], "heading_error": [0, 1]}},
           "references": {"supervised": reference, "pixels": {**reference, "r2": {"pixels": scores(0.1)},
                                                               "ci": {}, "ridge_at_edge": {}}}}
    legacy = {"r2": {"fmap": scores(-0.2, 1e4)}}  # written before ridge_at_edge: one penalty, the old grid's top
    entries = [SimpleNamespace(suite="s", encoder=name, runs=[SimpleNamespace(probe=p)])
               for name, p in (("new", new), ("old", legacy))]
    rows = probe_rows(entries)
    assert [r["row"] for r in rows] == ["supervised (reference)", "new", "old", "pixels (reference)"]
    lines = probe_markdown(rows, {"lateral_offset": "px", "heading_error": "px"})
    assert "| *supervised (reference)* | fmap | 0.900 [0.800, 0.950] | 0.900 |" in lines
    # a target at the grid's largest ridge is the mean predictor's: "mean", never its number
    assert "| new | fmap | 0.400 [0.200, 0.500] | mean |" in lines
    assert "| old | fmap | mean | mean |" in lines
    assert not any("-0.200" in line for line in lines)
    assert rows[1]["heading_error"] is None and rows[1]["heading_error_mean"] is True  # nor in the JSON rows


def test_reference_rows_of_two_renders_are_named_by_the_encoders_that_carry_them():
    # the same corpus recipe rendered twice (the head board's first and second stretch): two supervised
    # rows of one width, told apart by the encoders whose probes ran on each
    from types import SimpleNamespace

    from offenc_bench.report.probe_table import probe_rows

    def probe(value, reference_value, width=8):
        reference = {"r2": {"fmap": {"ridge": 1.0, "lateral_offset": reference_value}}, "width": width}
        return {"r2": {"fmap": {"ridge": 1.0, "lateral_offset": value}}, "references": {"supervised": reference}}

    entries = [SimpleNamespace(suite="s", encoder=name, runs=[SimpleNamespace(probe=p)])
               for name, p in (("random", probe(0.1, 0.45)), ("moco", probe(0.0, 0.56)),
                               ("byol", probe(0.05, 0.56)))]
    names = [r["row"] for r in probe_rows(entries) if r["kind"] == "reference"]
    assert sorted(names) == ["supervised (reference) (for byol, moco)", "supervised (reference) (for random)"]
    # one reference for every encoder: no suffix; two widths: the width tells them apart
    assert [r["row"] for r in probe_rows(entries[1:]) if r["kind"] == "reference"] == ["supervised (reference)"]
    # one encoder's runs on two renders (moco's seeds across two machines): the runs per encoder tell them apart
    entries.append(SimpleNamespace(suite="s", encoder="moco", runs=[SimpleNamespace(probe=probe(0.0, 0.51)),
                                                                    SimpleNamespace(probe=probe(0.0, 0.51))]))
    rows = [r for r in probe_rows(entries) if r["kind"] == "reference"]
    assert sorted((r["row"], r["lateral_offset"]) for r in rows) == [
        ("supervised (reference) (for byol: 1 run, moco: 1 run)", 0.56),
        ("supervised (reference) (for moco: 2 runs)", 0.51),
        ("supervised (reference) (for random: 1 run)", 0.45)]
    wide = [SimpleNamespace(suite="s", encoder="wide", runs=[SimpleNamespace(probe=probe(0.2, 0.6, width=16))])]
    assert sorted(r["row"] for r in probe_rows(entries[:1] + wide) if r["kind"] == "reference") == [
        "supervised (reference) w16", "supervised (reference) w8"]


def test_the_probe_caption_names_the_reference_rows_the_table_has():
    from types import SimpleNamespace

    from offenc_bench.report.probe_table import probe_markdown, probe_rows

    scores = {"fmap": {"ridge": 1.0, "lateral_offset": 0.2}}
    pixels = {"r2": {"pixels": {"ridge": 1.0, "lateral_offset": 0.1}}}
    both = {"r2": scores, "references": {"pixels": pixels, "supervised": {"r2": scores, "width": 8}}}
    alone = {"r2": scores, "references": {"pixels": pixels}}
    for probe, says in ((both, "between two reference rows"), (alone, "probe.supervised_steps is 0")):
        rows = probe_rows([SimpleNamespace(suite="s", encoder="e", runs=[SimpleNamespace(probe=probe)])])
        assert says in probe_markdown(rows)[2]


def test_the_probe_feeds_the_encoder_on_its_own_device_and_reads_the_features_back_on_the_cpu():
    """An encoder on another device (``meta`` standing in for a GPU): every batch the probe hands it must
    be on that device; before, the probe fed it CPU batches and failed after the run had trained."""
    import torch

    from offenc_bench.run.probe.linear import encode

    class DeviceCheckingEncoder(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.register_buffer("anchor", torch.zeros(1, device="meta"))
            self.seen: list[torch.device] = []

        def forward(self, clips):
            self.seen.append(clips.device)
            if clips.device != self.anchor.device:
                raise RuntimeError(f"input on {clips.device}, the model on {self.anchor.device}")
            return {"fmap": torch.ones(clips.shape[0], 2, 1, 3, 3)}

    encoder = DeviceCheckingEncoder()
    features = encode(encoder, [torch.zeros(4, 3, 4, 8, 8), torch.zeros(2, 3, 4, 8, 8)])
    assert [d.type for d in encoder.seen] == ["meta", "meta"]
    assert features["fmap"].shape == (6, 18) and features["fmap"].dtype.name == "float64"


def test_a_row_of_several_probes_takes_its_number_from_those_that_did_not_predict_the_mean():
    from types import SimpleNamespace

    from offenc_bench.report.probe_table import probe_markdown, probe_rows

    def probe(value, edge):
        return {"r2": {"fmap": {"ridge": 1.0, "lateral_offset": value}},
                "ridge_at_edge": {"fmap": {"lateral_offset": "largest"} if edge else {}}}

    runs = [SimpleNamespace(probe=p) for p in (probe(0.2, False), probe(-0.01, True), probe(0.3, False))]
    rows = probe_rows([SimpleNamespace(suite="s", encoder="e2e", runs=runs)])
    assert rows[0]["lateral_offset"] == pytest.approx(0.25)  # median of 0.2 and 0.3, not of -0.01 too
    assert rows[0]["lateral_offset_edge"] == "largest-some"  # board-sanity's "largest" means every probe did
    assert "| e2e | fmap | 0.250 (mean in some probes) |" in probe_markdown(rows)


def test_paper_entries_named_by_preset_share_one_reference_task():
    """paper.yaml's encoders set ``preset: paper``, not ``width``: their reference group is read from the
    built encoder, so the Ray executor makes one references task for all of them, not one per run."""
    import json
    from pathlib import Path

    from offenc_bench.plugins import get_registry
    from offenc_bench.run.probe.cached import reference_group
    from offenc_bench.suite.load import load_suite

    registry = get_registry()
    suite = load_suite(Path(__file__).resolve().parents[1] / "suites" / "paper.yaml", registry=registry)
    one_per_entry = {r.encoder.name: r for r in suite.runs() if not r.control}
    groups = {reference_group(r, registry) for r in one_per_entry.values()}
    assert len(one_per_entry) == 7 and len(groups) == 1 and None not in groups
    assert json.loads(groups.pop())["width"] == 64  # the paper preset's
    assert all(reference_group(r, registry) is None for r in suite.runs() if r.control)
