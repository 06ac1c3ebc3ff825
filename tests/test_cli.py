"""The command line end to end on a tiny suite: results, curves, leaderboard, resume, plugins listing."""

from __future__ import annotations

import csv
import json
import shutil
import textwrap
from pathlib import Path

import pytest

from offenc_bench.cli import main

TINY = textwrap.dedent(
    """\
    suite: cli-tiny
    description: two runs of a few episodes
    routes: {file: routes_training.xml, ids: ["31"]}
    env: {name: highway, options: {image_size: 32}}
    episode: {max_steps: 20, reward: {lane_invasion: -2.0, collision: -30.0}}
    encoders: [{name: random, options: {width: 8}}]
    heads: [avg1d_s]
    algorithm: {name: ppo, options: {num_steps_per_env: 16, learning_rate: 0.001}}
    seeds: [0, 1]
    num_envs: 2
    budget: {episodes: 3}
    evaluation: {max_steps: 50}
    """
)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """Run the tiny suite once; later tests read what it wrote."""
    root = tmp_path_factory.mktemp("cli")
    suite = root / "tiny.yaml"
    suite.write_text(TINY)
    assert main(["run", str(suite), "--out", str(root / "out")]) == 0
    return suite, root / "out"


def test_run_writes_one_result_per_seed_with_the_documented_fields(finished):
    _, out = finished
    results = sorted((out / "cli-tiny").glob("*/result.json"))
    assert len(results) == 2
    data = json.loads(results[0].read_text())
    for key in ("suite", "encoder", "head", "algorithm", "seed", "env", "routes", "config", "encoder_shapes",
                "provenance", "wall_time_s", "episodes"):
        assert key in data, key
    assert data["encoder"] == "random" and data["head"] == "avg1d_s" and data["env"] == "highway"
    assert data["head_tap"] == "fmap"  # the head plugin's declared tap, which the report reads
    assert data["routes"] == {"file": "routes_training.xml", "ids": ["31"]}
    assert data["config"]["algorithm"]["options"]["gamma"] == 0.9  # paper default resolved in
    assert data["encoder_shapes"]["fmap"][0] == 64  # 8 * width
    assert "torch" in data["provenance"]["versions"]
    assert len(data["episodes"]) >= 3
    episode = data["episodes"][0]
    assert set(episode) == {"episode", "route_id", "reward", "steps", "lane_invasions", "collisions"}
    assert episode["route_id"] == "31" and 1 <= episode["steps"] <= 20
    # reward is exactly the suite's coefficients times the counted events
    for e in data["episodes"]:
        assert e["reward"] == pytest.approx(-2.0 * e["lane_invasions"] - 30.0 * e["collisions"])


def test_curves_csv_matches_the_result(finished):
    _, out = finished
    run = sorted(p for p in (out / "cli-tiny").iterdir() if p.is_dir())[0]
    rows = list(csv.DictReader((run / "curves.csv").open()))
    episodes = json.loads((run / "result.json").read_text())["episodes"]
    assert len(rows) == len(episodes)
    assert float(rows[-1]["reward"]) == pytest.approx(episodes[-1]["reward"])
    assert any((run / "tensorboard").rglob("events.out.tfevents*"))


def test_leaderboard_is_written(finished):
    _, out = finished
    text = (out / "leaderboard.md").read_text()
    assert text == (out / "report" / "leaderboard.md").read_text()  # one table: the report's
    assert "| random | avg1d_s | 2 |" in text
    assert "median over seeds" in text


def test_rerun_skips_finished_runs(finished, capsys):
    suite, out = finished
    before = {p: p.stat().st_mtime_ns for p in (out / "cli-tiny").glob("*/result.json")}
    assert main(["run", str(suite), "--out", str(out)]) == 0
    assert "finished earlier, skipped" in capsys.readouterr().err
    assert {p: p.stat().st_mtime_ns for p in (out / "cli-tiny").glob("*/result.json")} == before


def test_manifest_and_report_cover_the_suite_as_last_run(finished, tmp_path):
    suite, out = finished
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    assert sorted((copy / "cli-tiny" / "runs.txt").read_text().split()) == sorted(
        p.name for p in (copy / "cli-tiny").iterdir() if p.is_dir()
    )
    # one seed fewer: its run stays in the folder, but the manifest and report leave it out
    assert main(["run", str(suite), "--out", str(copy), "--set", "seeds=[1]"]) == 0
    [current] = (copy / "cli-tiny" / "runs.txt").read_text().split()
    assert current.startswith("random-avg1d_s-s1-") and (copy / "cli-tiny" / current / "result.json").is_file()
    report = json.loads((copy / "report" / "leaderboard.json").read_text())
    assert [(row["seeds"], row["seed_list"]) for row in report["rows"]] == [(1, "1")], report["rows"]


def test_plugins_json_lists_every_builtin(capsys):
    assert main(["plugins", "--json"]) == 0
    listing = json.loads(capsys.readouterr().out)
    assert listing["failed"] == [] and listing["conflicts"] == []
    entries = listing["plugins"]
    assert all({"name", "kind", "distribution", "version"} <= set(e) for e in entries)
    names = {(e["kind"], e["name"]) for e in entries}
    assert {("encoder", "random"), ("encoder", "e2e"), ("head", "avg2d_xl"), ("env", "highway"),
            ("algorithm", "ppo")} <= names


def test_help_everywhere(capsys):
    for argv in (["--help"], ["run", "--help"], ["validate", "--help"], ["plugins", "--help"]):
        with pytest.raises(SystemExit) as code:
            main(argv)
        assert code.value.code == 0
    assert "--set" in capsys.readouterr().out


def test_results_are_readable_back(finished):
    from offenc_bench.results.document import find_results, load_result

    _, out = finished
    paths = find_results(out)
    assert len(paths) == 2 and all(load_result(p)["schema_version"] == 2 for p in paths)
    broken = Path(paths[0]).with_name("broken.json")
    broken.write_text('{"schema_version": 2, "episodes": [')
    with pytest.raises(ValueError, match="broken.json: not valid JSON"):
        load_result(broken)
    # every run scored its final policy on the route as a CARLA leaderboard record
    records = load_result(paths[0])["records"]
    assert [r["route_id"] for r in records] == ["RouteScenario_31"]
    assert records[0]["meta"]["steps"] <= 50


def test_results_name_the_commit_the_process_started_with(monkeypatch):
    from offenc_bench.results import document as results

    commits = iter(["aaa", "bbb"])
    monkeypatch.setattr(results, "git_commit", lambda: next(commits))
    results._first_commit.cache_clear()
    try:
        assert results.provenance()["git_commit"] == "aaa"
        assert results.provenance()["git_commit"] == "aaa"  # a commit made mid-suite does not leak in
    finally:
        results._first_commit.cache_clear()


def test_our_warnings_print_as_one_line_and_the_hook_is_restored(monkeypatch, capsys):
    import warnings

    import offenc_bench.cli as cli
    import offenc_bench.run.probe.linear as probe

    def fake_main(argv):
        warnings.warn_explicit("probe of encoder x: ridge at the edge", probe.ProbeWarning, probe.__file__, 1)
        return 0

    monkeypatch.setattr(cli, "_main", fake_main)
    before = warnings.showwarning
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        assert cli.main([]) == 0
    assert warnings.showwarning is before
    err = capsys.readouterr().err
    assert "warning: probe of encoder x: ridge at the edge" in err and "warn_explicit" not in err
