"""Feature taps mean what their names say: ``proj`` is a learned projection or absent, heads declare the
tap they read, a suite cannot pair a ``proj`` head with an encoder that has none, and the report flags two
rows whose curves are identical."""

from __future__ import annotations

import json
import textwrap

import pytest
import torch
from report_synthetic import write_run

from offenc_bench.plugins import get_registry
from offenc_bench.report.aggregate import probe_tap
from offenc_bench.report.build import Settings, build_report
from offenc_bench.run.identity import run_id
from offenc_bench.run.preflight import check_suite
from offenc_bench.run.taps import check_taps, pooling_of_fmap
from offenc_bench.suite.errors import SuiteError
from offenc_bench.suite.load import load_suite

#: Every built-in frozen/trainable encoder at CPU-test size, and whether it has a learned projection.
ENCODERS = {"random": True, "e2e": True, "moco": True, "byol": True, "vae": True, "dpc": False, "yolopv2": False}


@pytest.mark.parametrize(("name", "has_proj"), ENCODERS.items())
def test_every_built_in_encoder_follows_the_tap_contract(name, has_proj):
    encoder = get_registry().get("encoder", name).build(width=8).eval()
    with torch.no_grad():
        taps = encoder(torch.rand(3, 3, 4, 32, 32, generator=torch.Generator().manual_seed(0)))
    check_taps(taps, batch=3, who=name)
    assert ("proj" in taps) is has_proj
    if has_proj:
        assert pooling_of_fmap(taps) is None


def test_a_pooled_fmap_is_not_a_projection():
    fmap = torch.rand(2, 6, 1, 3, 3)
    with pytest.raises(ValueError, match="'proj' is the global mean of 'fmap', not a learned projection"):
        check_taps({"fmap": fmap, "proj": fmap.mean(dim=(2, 3, 4))})
    with pytest.raises(ValueError, match="global max"):
        check_taps({"fmap": fmap, "proj": fmap.flatten(2).amax(dim=2)})
    check_taps({"fmap": fmap, "proj": fmap.mean(dim=(2, 3, 4)) @ torch.rand(6, 6)})  # a linear map of it is
    check_taps({"fmap": fmap})  # no proj: an encoder without a learned projection


@pytest.mark.parametrize(
    ("taps", "message"),
    [
        ({"proj": torch.rand(2, 4)}, "lacks 'fmap'"),
        ({"fmap": torch.rand(2, 4, 1, 2)}, "'fmap' must be a float tensor of rank 5"),
        ({"fmap": torch.rand(2, 4, 1, 2, 2), "extra": torch.rand(2, 3)}, r"taps \['extra'\] that an encoder of frames does not return"),
        ({"fmap": torch.rand(3, 4, 1, 2, 2)}, "has batch 3, the clips had 2"),
    ],
)
def test_tap_contract_errors_name_the_rule(taps, message):
    with pytest.raises(ValueError, match=message):
        check_taps(taps, batch=2)


def test_heads_declare_the_tap_they_read():
    registry = get_registry()
    taps = {name: registry.get("head", name).tap for name in registry.names("head")}
    assert taps == {f"{kind}_{size}": {"pro1d": "proj", "fc": "state"}.get(kind, "fmap")
                    for kind in ("pro1d", "avg1d", "avg2d", "fc") for size in ("s", "xl")}


SUITE = textwrap.dedent(
    """\
    suite: taps
    routes: {file: routes_training.xml, ids: ["31"]}
    env: {name: highway, options: {image_size: 32}}
    episode: {max_steps: 50}
    encoders:
      - {name: random, options: {width: 8}}
      - {name: dpc, options: {width: 8}}
    heads: [pro1d_s, avg1d_s]
    seeds: [0]
    num_envs: 2
    budget: {episodes: 2}
    """
)


def test_validate_refuses_a_proj_head_on_an_encoder_without_one(tmp_path):
    path = tmp_path / "suite.yaml"
    path.write_text(SUITE)
    registry = get_registry()
    with pytest.raises(SuiteError) as err:
        check_suite(load_suite(path, registry=registry), registry)
    message = str(err.value)
    assert "suite.yaml:8: heads[0]" in message
    assert "head 'pro1d_s' reads the 'proj' tap" in message and "encoder 'dpc' cannot feed" in message
    assert "exclude: [{encoder: dpc, head: pro1d_s}]" in message


def test_exclude_removes_cells_from_the_matrix(tmp_path):
    path = tmp_path / "suite.yaml"
    path.write_text(SUITE + 'exclude: [{encoder: dpc, head: "pro1d_*"}]\n')
    registry = get_registry()
    suite = load_suite(path, registry=registry)
    found = check_suite(suite, registry)
    assert sorted(found["features"]) == ["dpc/avg1d_s", "random/avg1d_s", "random/pro1d_s"]
    cells = [(r.encoder.name, r.head.name) for r in suite.runs()]
    assert cells == [("random", "pro1d_s"), ("random", "avg1d_s"), ("dpc", "avg1d_s")]
    # a rule leaves the ids of the cells it does not touch alone (finished runs are still found)
    plain = tmp_path / "plain.yaml"
    plain.write_text(SUITE)
    ids = {(r.encoder.name, r.head.name): run_id(r) for r in load_suite(plain, registry=registry).runs()}
    assert all(run_id(r) == ids[(r.encoder.name, r.head.name)] for r in suite.runs())


def test_an_exclude_rule_that_matches_nothing_is_an_error(tmp_path):
    path = tmp_path / "suite.yaml"
    path.write_text(SUITE + "exclude:\n  - {encoder: moco, head: pro1d_s}\n")
    with pytest.raises(SuiteError, match=r"suite.yaml:13: exclude\[0\]: \{encoder: moco, head: pro1d_s\} matches no"):
        load_suite(path, registry=get_registry())


def test_report_accepts_the_cells_a_suite_excludes(tmp_path):
    from offenc_bench.report.load import load_runs

    exclude = [{"encoder": "dpc", "head": "pro1d_*"}]
    for encoder, head in (("dpc", "avg1d_s"), ("moco", "avg1d_s"), ("moco", "pro1d_s")):
        write_run(tmp_path, "syn", encoder, head, 0, episodes=10, exclude=exclude, schema=2)  # exclude: v2
    assert load_runs([tmp_path]).issues == []
    for encoder, head in (("dpc", "avg1d_s"), ("moco", "avg1d_s"), ("moco", "pro1d_s")):  # no rule
        write_run(tmp_path / "other", "syn", encoder, head, 0, episodes=10, schema=2)
    [issue] = load_runs([tmp_path / "other"], allow_mixed=True).issues
    assert "entry dpc/pro1d_s has no runs at all" in issue.message


def test_report_reads_the_recorded_tap_not_the_head_name():
    assert probe_tap({"head": "my_head", "head_tap": "proj"}) == "proj"
    assert probe_tap({"head": "pro1d_s"}) == "proj"  # results written before head_tap: the built-in rule
    assert probe_tap({"head": "avg2d_s"}) == "fmap"


def test_report_flags_rows_with_identical_curves(tmp_path):
    for seed in (0, 1):
        write_run(tmp_path / "runs", "syn", "dpc", "avg1d_s", seed, episodes=40)
        write_run(tmp_path / "runs", "syn", "dpc", "pro1d_s", seed, episodes=40, curves_of=("dpc", "avg1d_s"))
        write_run(tmp_path / "runs", "syn", "moco", "avg1d_s", seed, episodes=40)
        write_run(tmp_path / "runs", "syn", "moco", "pro1d_s", seed, episodes=40)
    report = build_report([tmp_path / "runs"], tmp_path / "out", settings=Settings(resamples=200))
    assert report.warnings == [
        "syn: dpc/avg1d_s and dpc/pro1d_s have identical learning curves for every seed: the two rows "
        "measure one thing, not two results"
    ]
    flagged = {e.name: e.identical_to for e in report.entries}
    assert flagged == {"dpc/avg1d_s": ["dpc/pro1d_s"], "dpc/pro1d_s": ["dpc/avg1d_s"],
                       "moco/avg1d_s": [], "moco/pro1d_s": []}
    md = (tmp_path / "out" / "leaderboard.md").read_text()
    assert "**Warning: these rows do not measure what their names say:**" in md
    assert "IDENTICAL CURVES to dpc/avg1d_s" in md
    html = (tmp_path / "out" / "index.html").read_text()
    assert html.count('<tr class="flagged">') == 2 and 'class="warnings"' in html
    rows = json.loads((tmp_path / "out" / "leaderboard.json").read_text())["rows"]
    assert {r["encoder"] + "/" + r["head"]: r["identical_curves"] for r in rows}["moco/avg1d_s"] is None



def test_an_encoder_without_proj_exports_and_loads_as_fmap_only(tmp_path):
    from offenc_bench.pretrain.onnx_io import export_encoder, load_onnx_encoder

    encoder = get_registry().get("encoder", "dpc").build(width=8).eval()
    loaded = load_onnx_encoder(export_encoder(encoder, tmp_path / "dpc.onnx", 32))
    clips = torch.rand(2, 3, 4, 32, 32)
    with torch.no_grad():
        expected, got = encoder(clips), loaded(clips)
    assert set(got) == {"fmap"} and torch.allclose(got["fmap"], expected["fmap"], atol=1e-5)
