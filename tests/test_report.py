"""``build_report`` and ``offenc-bench report`` over result directories written by the real writer."""

from __future__ import annotations

import csv
import io
import json
import re
from pathlib import Path

import pytest
from report_synthetic import write_matrix, write_run

from offenc_bench.cli import main
from offenc_bench.report.build import ReportError, Settings, build_report
from offenc_bench.results.schema import canonical_digest

TINY_SUITE = """
suite: tiny
routes: {file: routes_training.xml, ids: ["31", "35"]}
env: {name: highway, options: {image_size: 32}}
episode: {max_steps: 60, reward: {lane_invasion: -2.0, collision: -30.0}}
encoders: [{name: random, options: {width: 8}}]
heads: [avg1d_s]
algorithm: {name: ppo}
seeds: [0]
num_envs: 2
budget: {env_steps: 1280}
evaluation: {max_steps: 60}
"""
FILES = ("leaderboard.md", "leaderboard.csv", "leaderboard.json", "index.html")
FAST = Settings(resamples=200)


@pytest.fixture(scope="module")
def matrix(tmp_path_factory) -> Path:
    """2 encoders x 2 heads x 2 seeds of one suite, schema 1, with probes."""
    root = tmp_path_factory.mktemp("runs")
    write_matrix(
        root,
        encoders=("e2e", "moco"),
        heads=("avg2d_s", "pro1d_s"),
        seeds=(0, 1),
        episodes=60,
        with_probe=True,
    )
    return root


def read_csv(path: Path) -> list[dict[str, str]]:
    lines = [line for line in path.read_text().splitlines() if not line.startswith("#")]
    return list(csv.DictReader(io.StringIO("\n".join(lines))))


def md_table(path: Path) -> tuple[list[str], list[list[str]]]:
    """Header and body cells of the first Markdown table."""
    lines = path.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(("| suite |", "| encoder |")))
    rows = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split(" | ")])
    return rows[0], rows[2:]


def test_report_writes_every_file_and_the_tables_agree(matrix, tmp_path):
    report = build_report([matrix], tmp_path, settings=FAST)
    for name in FILES:
        assert (tmp_path / name).stat().st_size > 0, name
    names = sorted(p.name for p in (tmp_path / "figures").iterdir())
    assert names == sorted(
        f"{stem}.{ext}"
        for stem in (
            "curves-avg2d_s",
            "curves-pro1d_s",
            "reward-vs-steps",
            "heads-heatmap",
            "e2e-vs-frozen",
            "reward-iqm",
            "probe-vs-score",
        )
        for ext in ("png", "svg")
    )
    assert len(report.entries) == 4 and not report.issues

    document = json.loads((tmp_path / "leaderboard.json").read_text())
    rows = document["rows"]
    csv_rows = read_csv(tmp_path / "leaderboard.csv")
    header, md_rows = md_table(tmp_path / "leaderboard.md")
    assert len(rows) == len(csv_rows) == len(md_rows) == 4
    assert list(csv_rows[0]) == document["columns"]
    for row, csv_row, md_row in zip(rows, csv_rows, md_rows, strict=True):
        for key, value in row.items():  # CSV holds the JSON numbers exactly (repr round trip)
            assert csv_row[key] == ("" if value is None else str(value)), key
        cell = dict(zip(header, md_row, strict=True))
        assert "suite" not in cell  # one suite: named in the heading, not in every row
        # schema-1 runs (this matrix) carry no digest: the table says so beside the encoder
        assert (cell["encoder"], cell["head"]) == (f"{row['encoder']} (unverified: 2 schema-1 runs)", row["head"])
        assert cell["reward"] == f"{row['reward']:.2f}"
        assert cell["reward IQM [95% CI]"] == (
            f"{row['reward_iqm']:.2f} [{row['reward_iqm_low']:.2f}, {row['reward_iqm_high']:.2f}]"
        )
        assert cell["probe R^2 fmap"] == f"{row['probe_fmap']:.3f}"
    # Sorted by the paper-view reward, best first; the synthetic moco learns faster than e2e.
    assert [r["reward"] for r in rows] == sorted((r["reward"] for r in rows), reverse=True)
    assert rows[0]["encoder"] == "moco" and rows[0]["head"] == "avg2d_s"
    # moco is compared with e2e (the paper's baseline) and e2e with... nothing else of the list here.
    assert {(r["encoder"], r["vs"]) for r in rows} == {("moco", "e2e"), ("e2e", None)}
    # The rules travel with every table.
    for name in ("leaderboard.md", "leaderboard.csv"):
        text = (tmp_path / name).read_text()
        assert "interquartile mean" in text and "stratified bootstrap" in text and "Mann-Whitney" in text
    assert set(document["metadata"]["rules"]) >= {
        "paper_view",
        "robust_view",
        "probability_of_improvement",
        "episodes_to_threshold",
        "probe",
    }
    assert len(document["metadata"]["inputs"]) == 8
    assert {(p["x"], p["y"]) for p in document["probability_of_improvement"]} == {
        ("e2e", "moco"),
        ("moco", "e2e"),
    }


def test_paper_view_cell_is_the_median_over_seeds_of_last_window_means(matrix, tmp_path):
    build_report([matrix], tmp_path, settings=FAST)
    rows = {
        (r["encoder"], r["head"]): r for r in json.loads((tmp_path / "leaderboard.json").read_text())["rows"]
    }
    for encoder, head in rows:
        results = [
            json.loads(p.read_text())
            for p in sorted((matrix / "synthetic").glob(f"{encoder}-{head}-s*/result.json"))
        ]
        # by hand: 60 episodes -> the last 20 (a third, below the 100-episode window); two seeds -> their mean
        cells = [sum(e["reward"] for e in r["episodes"][-20:]) / 20 for r in results]
        assert [len(r["episodes"]) for r in results] == [60, 60]
        assert rows[(encoder, head)]["reward"] == pytest.approx((cells[0] + cells[1]) / 2)
        assert rows[(encoder, head)]["seeds"] == 2


def test_schema_2_records_add_evaluation_score_columns(tmp_path):
    runs = tmp_path / "runs"
    write_matrix(
        runs, encoders=("random", "moco"), heads=("avg1d_s",), seeds=(0, 1, 2), episodes=30, schema=2
    )
    build_report([runs], tmp_path / "out", settings=FAST)
    rows = json.loads((tmp_path / "out" / "leaderboard.json").read_text())["rows"]
    for row in rows:
        assert row["records"] == 9  # 3 seeds x 3 routes
        assert (
            0
            <= row["score_composed_iqm_low"]
            <= row["score_composed_iqm"]
            <= row["score_composed_iqm_high"]
            <= 100
        )
        assert 0 <= row["score_penalty_iqm"] <= 1
    header, _ = md_table(tmp_path / "out" / "leaderboard.md")
    assert "driving score IQM [95% CI]" in header and "route completion IQM [95% CI]" in header
    assert not any(k.startswith("probe_") for k in rows[0])  # no probes, no probe columns


def test_schema_1_results_have_no_score_columns(matrix, tmp_path):
    build_report([matrix], tmp_path, settings=FAST)
    header, _ = md_table(tmp_path / "leaderboard.md")
    assert not any("driving score" in h for h in header)
    assert "score_composed_iqm" not in json.loads((tmp_path / "leaderboard.json").read_text())["columns"]


def test_different_suites_are_refused_naming_both_and_the_runs(tmp_path):
    a = write_run(tmp_path, "alpha", "random", "avg1d_s", 0, episodes=20)
    b = write_run(tmp_path, "beta", "random", "avg1d_s", 0, episodes=20, image_size=64)
    with pytest.raises(ReportError) as caught:
        build_report([a, b], tmp_path / "out")
    message = str(caught.value)
    assert "'alpha'" in message and "'beta'" in message
    assert str(a / "result.json") in message and str(b / "result.json") in message
    assert "env.options.image_size: 32 vs 64" in message and "--allow-mixed" in message
    assert not (tmp_path / "out" / "leaderboard.md").exists()

    report = build_report([a, b], tmp_path / "out", allow_mixed=True, settings=FAST)
    assert {e.suite for e in report.entries} == {"alpha", "beta"}
    header, md_rows = md_table(tmp_path / "out" / "leaderboard.md")
    assert header[0] == "suite" and sorted(r[0] for r in md_rows) == ["alpha", "beta"]
    meta = json.loads((tmp_path / "out" / "leaderboard.json").read_text())["metadata"]
    assert [i["kind"] for i in meta["accepted_issues"]] == ["suite"]
    assert "accepted with --allow-mixed" in (tmp_path / "out" / "leaderboard.md").read_text()


def test_one_suite_name_with_two_configs_is_two_suites(tmp_path):
    a = write_run(tmp_path / "m1", "same", "random", "avg1d_s", 0, episodes=20)
    b = write_run(tmp_path / "m2", "same", "random", "avg1d_s", 1, episodes=20, image_size=64)
    with pytest.raises(ReportError, match=r"env\.options\.image_size: 32 vs 64"):
        build_report([a, b], tmp_path / "out")
    report = build_report([a, b], tmp_path / "out", allow_mixed=True, settings=FAST)
    assert len(report.entries) == 2 and all(
        re.fullmatch(r"same#[0-9a-f]{8}", e.suite) for e in report.entries
    )


def test_runs_of_one_suite_from_several_machines_merge(tmp_path):
    # Seeds 0 and 1 ran on one machine, seed 2 on another: one table, no complaint.
    write_matrix(tmp_path / "machine1", encoders=("random",), heads=("avg1d_s",), seeds=(0, 1), episodes=20)
    write_matrix(tmp_path / "machine2", encoders=("random",), heads=("avg1d_s",), seeds=(2,), episodes=20)
    report = build_report([tmp_path / "machine1", tmp_path / "machine2"], tmp_path / "out", settings=FAST)
    assert [e.seeds for e in report.entries] == [[0, 1, 2]]


def test_an_encoder_on_two_sets_of_weights_is_mixed_input(tmp_path):
    # a pretraining redone on a re-rendered corpus: the same checkpoint id, other weights
    runs = tmp_path / "runs"
    old, new = "a" * 64, "b" * 64
    for head in ("avg2d_s", "pro1d_s"):
        for seed in (0, 1, 2):
            write_run(runs, "heads", "moco", head, seed, episodes=20, schema=2,
                      weights=new if (head, seed) == ("avg2d_s", 1) else old)
            write_run(runs, "heads", "random", head, seed, episodes=20, schema=2)
    with pytest.raises(ReportError) as caught:
        build_report([runs], tmp_path / "out")
    assert ("suite 'heads': encoder moco ran on 2 different weights (sha256 aaaaaaaaaaaa: avg2d_s seeds 0, 2, "
            "pro1d_s seeds 0, 1, 2; sha256 bbbbbbbbbbbb: avg2d_s seeds 1); rerun its runs on one checkpoint "
            "file") in str(caught.value)
    assert "encoder random" not in str(caught.value)  # runs without a checkpoint are not compared
    report = build_report([runs], tmp_path / "out", allow_mixed=True, settings=FAST)
    assert [issue.kind for issue in report.issues] == ["weights"]
    # one set of weights for every run of the encoder: one table
    write_run(runs, "heads", "moco", "avg2d_s", 1, episodes=20, schema=2, weights=old)
    build_report([runs], tmp_path / "out2", settings=FAST)


def test_missing_seeds_are_reported(tmp_path):
    runs = tmp_path / "runs"
    write_matrix(runs, encoders=("random", "moco"), heads=("avg1d_s",), seeds=(0, 1, 2), episodes=20)
    for path in (runs / "synthetic" / "moco-avg1d_s-s2").iterdir():
        path.unlink()
    (runs / "synthetic" / "moco-avg1d_s-s2").rmdir()
    with pytest.raises(ReportError) as caught:
        build_report([runs], tmp_path / "out")
    message = str(caught.value)
    assert "entry moco/avg1d_s lacks seeds 2 (has 0, 1, other entries have 0, 1, 2" in message
    assert str(runs / "synthetic" / "moco-avg1d_s-s0" / "result.json") in message
    report = build_report([runs], tmp_path / "out", allow_mixed=True, settings=FAST)
    assert {e.encoder: e.seeds for e in report.entries} == {"random": [0, 1, 2], "moco": [0, 1]}


def test_mixed_schema_versions_are_refused_unless_allowed(tmp_path):
    write_run(tmp_path / "runs", "s", "random", "avg1d_s", 0, episodes=20, schema=1)
    write_run(tmp_path / "runs", "s", "random", "avg1d_s", 1, episodes=20, schema=2)
    with pytest.raises(
        ReportError, match=r"different result schema versions: version 1 \(1 runs\): .*s0.*version 2"
    ):
        build_report([tmp_path / "runs"], tmp_path / "out")
    report = build_report([tmp_path / "runs"], tmp_path / "out", allow_mixed=True, settings=FAST)
    assert report.entries[0].records == 3  # only the schema-2 run has records


def test_a_version_2_file_set_back_to_version_1_is_refused(tmp_path):
    # An edit that also deletes the digest and says "version 1" must not pass as an old, unverifiable file.
    directory = write_run(tmp_path / "runs", "s", "random", "avg1d_s", 0, episodes=20, schema=2)
    data = json.loads((directory / "result.json").read_text())
    data["schema_version"] = 1
    del data["digest"]
    data["summary"]["reward"] = 0.0
    (directory / "result.json").write_text(json.dumps(data))
    with pytest.raises(ReportError, match=r"schema_version is 1, but the file holds version-2 fields "
                                          r"\(records, evaluation, head_tap, control, role, exclude\): a version-2 result"):
        build_report([tmp_path / "runs"], tmp_path / "out", allow_mixed=True, settings=FAST)


def test_version_1_rows_are_marked_unverified_in_the_table_and_the_page(tmp_path):
    write_run(tmp_path / "runs", "s", "random", "avg1d_s", 0, episodes=20, schema=1)
    write_run(tmp_path / "runs", "s", "moco", "avg1d_s", 0, episodes=20, schema=2)
    report = build_report([tmp_path / "runs"], tmp_path / "out", allow_mixed=True, settings=FAST)
    assert {e.encoder: e.unverified for e in report.entries} == {"random": 1, "moco": 0}
    markdown = (tmp_path / "out" / "leaderboard.md").read_text()
    assert "| random (unverified: 1 schema-1 run) |" in markdown and "| moco |" in markdown
    assert "Rows marked *unverified* hold schema-1 results" in markdown
    assert "random (unverified: 1 schema-1 run)" in (tmp_path / "out" / "index.html").read_text()


def test_duplicate_runs_are_named(tmp_path):
    write_run(tmp_path / "a", "s", "random", "avg1d_s", 0, episodes=20)
    write_run(tmp_path / "b", "s", "random", "avg1d_s", 0, episodes=20)
    with pytest.raises(ReportError, match=r"random/avg1d_s seed 0 appears 2 times"):
        build_report([tmp_path], tmp_path / "out")


def corrupt(directory: Path, edit) -> Path:
    file = directory / "result.json"
    file.write_text(edit(file.read_text()))
    return file


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (lambda text: text[: len(text) // 2], "not valid JSON"),
        (lambda text: "", "not valid JSON"),
        (
            lambda text: text.replace('"schema_version": 1', '"schema_version": 99'),
            "schema_version 99 is not supported",
        ),
        (
            lambda text: json.dumps({k: v for k, v in json.loads(text).items() if k != "episodes"}),
            "missing field 'episodes'",
        ),
        (lambda text: json.dumps(json.loads(text) | {"seed": "0"}), "field 'seed' is str, expected integer"),
        (
            lambda text: json.dumps(json.loads(text) | {"head": "avg2d_s"}),
            "field 'head' is 'avg2d_s' but config says",
        ),
        (
            lambda text: json.dumps(json.loads(text) | {"episodes": json.loads(text)["episodes"][1:]}),
            "episodes[0].episode is 1",
        ),
        (
            lambda text: json.dumps(
                json.loads(text) | {"summary": json.loads(text)["summary"] | {"reward": 0.0}}
            ),
            "summary.reward is 0.0 but the episodes give",
        ),
    ],
    ids=[
        "truncated",
        "empty",
        "unknown-version",
        "missing-field",
        "wrong-type",
        "identity",
        "cut-episodes",
        "summary",
    ],
)
def test_tampered_or_truncated_results_are_rejected_naming_the_file(tmp_path, edit, expected):
    run = write_run(tmp_path / "runs", "s", "random", "avg1d_s", 0, episodes=20)
    file = corrupt(run, edit)
    for allow_mixed in (False, True):  # --allow-mixed never lets a broken file through
        with pytest.raises(ReportError) as caught:
            build_report([tmp_path / "runs"], tmp_path / "out", allow_mixed=allow_mixed)
        assert str(caught.value).startswith(str(file)) and expected in str(caught.value)


def test_an_edited_schema_2_result_fails_its_digest(tmp_path):
    run = write_run(tmp_path / "runs", "s", "random", "avg1d_s", 0, episodes=20, schema=2)
    # A schema-valid edit only the digest can catch: a note in a record's meta.
    file = corrupt(
        run,
        lambda text: json.dumps(
            json.loads(text)
            | {"records": [r | {"meta": {"note": "edited"}} for r in json.loads(text)["records"]]}
        ),
    )
    with pytest.raises(
        ReportError, match=re.escape(str(file)) + r": rejected: its content does not match its digest"
    ):
        build_report([run], tmp_path / "out")


def test_episodes_that_disagree_with_curves_csv_are_rejected(tmp_path):
    run = write_run(tmp_path / "runs", "s", "random", "avg1d_s", 0, episodes=20)
    curves = run / "curves.csv"
    lines = curves.read_text().splitlines()
    curves.write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(ReportError, match=r"curves\.csv has 19 episodes but episodes has 20"):
        build_report([run], tmp_path / "out")
    lines[3] = lines[3].replace(",0,", ",5,", 1) if ",0," in lines[3] else lines[3] + "9"
    curves.write_text("\n".join(lines) + "\n")
    with pytest.raises(ReportError, match=r"curves\.csv row 4 .* differs from episodes\[2\]"):
        build_report([run], tmp_path / "out")


def test_bad_evaluation_records_are_rejected(tmp_path):
    run = write_run(tmp_path / "runs", "s", "random", "avg1d_s", 0, episodes=20, schema=2)

    def edit(text):
        data = json.loads(text)
        data["records"][1]["scores"]["score_composed"] = 99.0
        data["digest"] = canonical_digest(data)  # a writer bug, not an edit: the digest cannot tell
        return json.dumps(data)

    file = corrupt(run, edit)
    with pytest.raises(
        ReportError, match=re.escape(str(file)) + r".*records\[1\]\.scores\.score_composed is 99\.0"
    ):
        build_report([run], tmp_path / "out")


def test_checks_are_a_list_the_digest_check_can_join(tmp_path, monkeypatch):
    run = write_run(tmp_path / "runs", "s", "random", "avg1d_s", 0, episodes=20)
    import offenc_bench.results.checks as checks_module

    monkeypatch.setattr(checks_module, "CHECKS", [*checks_module.CHECKS, lambda data, file: ["digest mismatch"]])
    with pytest.raises(ReportError, match=r"result\.json: rejected: digest mismatch"):
        build_report([run], tmp_path / "out")


def test_cli_report_exit_codes(tmp_path, capsys):
    runs = tmp_path / "runs"
    write_matrix(runs, encoders=("random",), heads=("avg1d_s",), seeds=(0, 1), episodes=20)
    write_run(runs, "other", "random", "avg1d_s", 0, episodes=20)
    out = tmp_path / "out"
    assert main(["report", str(runs / "synthetic"), "--out", str(out), "--resamples", "200"]) == 0
    assert "1 entries from 2 runs" in capsys.readouterr().out
    assert main(["report", str(runs), "--out", str(out)]) == 2
    assert "different suites" in capsys.readouterr().err
    assert main(["report", str(runs), "--out", str(out), "--allow-mixed", "--resamples", "200"]) == 0
    assert "mixed input accepted" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "nowhere"), "--out", str(out)]) == 2
    assert "no such file or directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty"), "--out", str(out)]) == 2
    assert "no result.json under this directory" in capsys.readouterr().err
    assert (
        main(
            [
                "report",
                str(runs / "synthetic" / "random-avg1d_s-s0" / "result.json"),
                "--out",
                str(out),
                "--resamples",
                "5",
            ]
        )
        == 2
    )


@pytest.mark.slow
def test_report_over_a_real_tiny_run(tmp_path, one_torch_thread):
    """The report reads what `offenc-bench run` writes (about 10 s on 2 cores; one torch thread: several
    times faster than two when other jobs share the cores)."""
    suite = tmp_path / "tiny.yaml"
    suite.write_text(TINY_SUITE)
    assert main(["run", str(suite), "--out", str(tmp_path / "runs")]) == 0
    assert main(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 0
    [row] = json.loads((tmp_path / "out" / "leaderboard.json").read_text())["rows"]
    assert (row["suite"], row["encoder"], row["head"], row["seeds"]) == ("tiny", "random", "avg1d_s", 1)
    assert row["records"] == 2 and 0 <= row["score_composed_iqm"] <= 100  # one evaluation record per route
    # The paper-view cell is the number `run` printed into its own leaderboard.md.
    assert f"| {row['reward']:.2f} |" in (tmp_path / "runs" / "leaderboard.md").read_text()


def test_runs_with_head_options_are_one_suite_and_another_rule_is_another_head(tmp_path):
    """A suite's ``algorithm.head_options`` gives some heads other options (written beside the suite's as
    ``head_algorithm_options``): their runs stay one suite with the others, and the same head under
    another rule gets its own row."""
    runs = tmp_path / "runs"
    xl = {"head_algorithm_options": {"learning_rate": 1e-4}}
    for seed in (0, 1):
        write_run(runs, "board", "moco", "avg2d_s", seed, schema=2)
        write_run(runs, "board", "moco", "avg2d_xl", seed, schema=2, config_extra=xl)
    report = build_report([runs], tmp_path / "one", settings=FAST)
    assert not report.issues
    assert sorted((e.suite, e.head) for e in report.entries) == [("board", "avg2d_s"), ("board", "avg2d_xl")]
    for seed in (0, 1):
        write_run(tmp_path / "other", "board", "moco", "avg2d_xl", seed, schema=2,
                  config_extra={"head_algorithm_options": {"learning_rate": 3e-4}})
    mixed = build_report([runs, tmp_path / "other"], tmp_path / "two", settings=FAST)
    labels = sorted(e.head for e in mixed.entries)
    assert len(labels) == 3 and labels[0] == "avg2d_s" and all(label.startswith("avg2d_xl") for label in labels[1:])
    assert len(set(labels)) == 3  # the two rules' avg2d_xl runs are two rows, never merged
