"""A submission is untrusted input. Each class of hostile file (built here at run time, tiny) ends in exit 2
with one line naming the file and no traceback, quickly and in little memory, and writes nothing outside
the output folder or the board."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from cli_process import cli_env
from report_synthetic import write_matrix, write_run

from offenc_bench.cli import main
from offenc_bench.results.document import canonical_digest
from offenc_bench.safe_io import UnsafeInputError, check_name, inside

#: Every hostile case must end within this and below this much memory (the child's peak RSS).
TIME_LIMIT_S = 120
MEMORY_LIMIT = 1 << 30


def one_error_line(text: str) -> str:
    assert "Traceback" not in text, text
    errors = [line for line in text.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, text
    return errors[0]


def board(tmp_path: Path) -> Path:
    """A published board of two encoders x one head x two seeds (schema 2), its report built."""
    root = tmp_path / "board"
    write_matrix(root / "runs", suite="b", encoders=("random", "moco"), heads=("avg2d_s",), seeds=(0, 1), schema=2)
    return root


def forged(tmp_path: Path, run_id: str, **changes) -> Path:
    """A submission of one digest-correct result whose ``run_id`` (or other fields) a hostile submitter chose."""
    folder = write_run(tmp_path / "sub", "b", "byol", "avg2d_s", 0, schema=2)
    result = json.loads((folder / "result.json").read_text())
    result.update(run_id=run_id, **changes)
    result["digest"] = canonical_digest(result)
    (folder / "result.json").write_text(json.dumps(result))
    return tmp_path / "sub"


@pytest.mark.parametrize("run_id", ["../../../../ESCAPED/seed0", "../../../runs/b/extra", ".hidden", "a/b"])
def test_a_run_id_that_is_a_path_is_refused_by_submit_and_report(tmp_path, capsys, run_id):
    leaderboard = board(tmp_path)
    submission = forged(tmp_path, run_id)
    before = sorted(p for p in tmp_path.rglob("*"))
    assert main(["submit", str(submission), "--leaderboard", str(leaderboard), "--check-only"]) == 2
    assert "run_id" in one_error_line(capsys.readouterr().err)
    assert main(["submit", str(submission), "--leaderboard", str(leaderboard)]) == 2
    assert "run_id" in one_error_line(capsys.readouterr().err)
    assert main(["report", str(submission), "--out", str(tmp_path / "report")]) == 2
    assert "run_id" in one_error_line(capsys.readouterr().err)
    assert sorted(p for p in tmp_path.rglob("*")) == before  # nothing written anywhere


def test_a_run_list_or_shard_file_naming_a_path_outside_is_refused(tmp_path, capsys):
    write_matrix(tmp_path / "outside", suite="o", encoders=("random",), heads=("avg2d_s",), seeds=(0,), schema=2)
    folder = tmp_path / "results" / "s"
    folder.mkdir(parents=True)
    leaderboard = board(tmp_path)
    (folder / "runs.txt").write_text("../../outside/o/random-avg2d_s-s0\n")
    assert main(["submit", str(folder), "--leaderboard", str(leaderboard), "--check-only"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "runs.txt" in line and "not a plain name" in line
    (folder / "runs.txt").unlink()
    write_run(tmp_path / "results", "s", "random", "avg2d_s", 0, schema=2)  # a genuine run beside the shard file
    shard = {"suite": "o", "shard": 1, "of": 1, "runs": [str(tmp_path / "outside" / "o" / "random-avg2d_s-s0")]}
    (folder / "shard-1-of-1.json").write_text(json.dumps(shard))
    assert main(["report", str(folder), "--out", str(tmp_path / "r2")]) == 2
    err = capsys.readouterr().err
    assert "shard-1-of-1.json: not a readable shard file" in err and "is not a plain name" in err
    assert "Traceback" not in err
    (folder / "shard-1-of-1.json").write_text(json.dumps({**shard, "runs": [], "of": 10**12}))
    assert main(["report", str(folder), "--out", str(tmp_path / "r3")]) == 2
    err = capsys.readouterr().err
    assert "want integers 1 <= shard <= of <= 100,000" in err and "Traceback" not in err
    assert not any((tmp_path / name).exists() for name in ("r1", "r2", "r3"))


def test_names_are_plain_names_and_paths_stay_inside_their_root(tmp_path):
    assert check_name("random-avg2d_s-s0-a7ae250f1c", "run", "x") == "random-avg2d_s-s0-a7ae250f1c"
    for bad in ("..", ".", ".x", "a/b", "", "a" * 201, "a\\b", 7):
        with pytest.raises(UnsafeInputError, match="is not a plain name"):
            check_name(bad, "run", "runs.txt")
    (tmp_path / "root").mkdir()
    (tmp_path / "root" / "link").symlink_to(tmp_path)
    assert inside(tmp_path / "root", tmp_path / "root" / "a", "x")
    with pytest.raises(UnsafeInputError, match="lies outside"):
        inside(tmp_path / "root", tmp_path / "root" / "link" / "secret", "runs.txt")


def test_a_suite_named_dot_dot_is_refused(tmp_path, capsys):
    suite = tmp_path / "s.yaml"
    suite.write_text(textwrap.dedent("""\
        suite: ..
        routes: {file: routes_training.xml, ids: ["31"]}
        env: {name: highway}
        encoders: [random]
        heads: [avg2d_s]
        seeds: [0]
        budget: {episodes: 1}
        """))
    assert main(["validate", str(suite)]) == 2
    assert "suite" in one_error_line(capsys.readouterr().err)


def test_result_files_that_are_not_text_or_nest_too_deeply_are_refused_with_one_line(tmp_path, capsys):
    folder = write_run(tmp_path / "runs", "s", "random", "avg2d_s", 0, schema=2)
    for content in (b"\xff\xfe{" + b"0" * 10, b"[" * 200_000 + b"]" * 200_000):
        (folder / "result.json").write_bytes(content)
        assert main(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "r")]) == 2
        line = one_error_line(capsys.readouterr().err)
        assert "result.json" in line and ("not UTF-8" in line or "nested too deeply" in line)
    assert not (tmp_path / "r").exists()


def test_csv_cells_a_spreadsheet_would_run_are_neutralised_and_markdown_carries_no_html(tmp_path):
    folder = write_run(tmp_path / "runs", "s", "random", "avg2d_s", 0, schema=2)
    result = json.loads((folder / "result.json").read_text())
    result["encoder"] = result["config"]["encoder"]["name"] = '=HYPERLINK("http://x")<script>'
    result["digest"] = canonical_digest(result)
    (folder / "result.json").write_text(json.dumps(result))
    assert main(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "r")]) == 0
    csv_text = (tmp_path / "r" / "leaderboard.csv").read_text()
    assert '\'=HYPERLINK(""http://x"")<script>' in csv_text and ",=HYPERLINK" not in csv_text
    markdown = (tmp_path / "r" / "leaderboard.md").read_text()
    assert "<script>" not in markdown and "&lt;script>" in markdown
    page = (tmp_path / "r" / "index.html").read_text()
    assert 'x")<script>' not in page and "&lt;script&gt;" in page


#: One child runs every case (one interpreter start instead of one a case): each case's exit code, its
#: stderr and the child's peak RSS after it (Linux's VmHWM), as JSON lines on stdout.
CASES_CHILD = """
import contextlib, io, json, sys
from offenc_bench.cli import main
for args in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(args)
    # VmHWM: this process's own peak RSS (ru_maxrss would carry the forking test worker's over the exec)
    status = open("/proc/self/status").read()
    peak = int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmHWM"))) * 1024
    print(json.dumps({"args": args, "code": code, "stderr": err.getvalue(), "peak": peak}), flush=True)
"""


def test_an_alias_bomb_a_fifo_and_a_device_end_in_one_line_quickly_and_in_little_memory(tmp_path):
    bomb = tmp_path / "bomb.yaml"
    levels = ['a0: &a0 ["x", "x", "x", "x", "x", "x", "x", "x", "x"]']
    levels += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 9)]
    bomb.write_text("\n".join(levels) + "\nsuite: *a8\n")  # about 900 bytes, 9^9 values expanded
    assert bomb.stat().st_size < 1000
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    runs = tmp_path / "runs" / "s" / "r"
    runs.mkdir(parents=True)
    os.mkfifo(runs / "result.json")
    cases = [(["validate", str(bomb)], "expands to more than 100,000 values through its aliases"),
             (["validate", str(fifo)], "the suite is a FIFO, not a regular file"),
             (["validate", "/dev/zero"], "the suite is a device or socket, not a regular file"),
             (["report", str(tmp_path / "runs"), "--out", str(tmp_path / "r")], "the result is a FIFO")]
    done = subprocess.run([sys.executable, "-c", CASES_CHILD, json.dumps([args for args, _ in cases])],
                          cwd=tmp_path, env=cli_env(), capture_output=True, text=True, timeout=TIME_LIMIT_S)
    outcomes = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    assert len(outcomes) == len(cases), done.stderr
    for (args, message), outcome in zip(cases, outcomes, strict=True):
        assert outcome["code"] == 2, outcome
        assert message in one_error_line(outcome["stderr"])
        assert outcome["peak"] < MEMORY_LIMIT, outcome  # the child's own peak, torch imported included
    assert not (tmp_path / "r").exists()


def submittable(folder: Path) -> Path:
    """Give every synthetic result under ``folder`` the provenance a submission needs (a suite SHA-256)."""
    for file in folder.rglob("result.json"):
        result = json.loads(file.read_text())
        result["provenance"]["suite_sha256"] = "0" * 64
        result["digest"] = canonical_digest(result)
        file.write_text(json.dumps(result))
    return folder


def tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_a_failed_merge_leaves_the_board_byte_identical(tmp_path, monkeypatch, capsys):
    import offenc_bench.report.build as build

    leaderboard = board(tmp_path)
    build.build_report([leaderboard / "runs"], leaderboard)
    before = tree(leaderboard)
    submission = tmp_path / "sub"
    write_matrix(submission, suite="b", encoders=("byol",), heads=("avg2d_s",), seeds=(0, 1), schema=2)
    submittable(submission)

    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(build, "build_report", broken)
    assert main(["submit", str(submission), "--leaderboard", str(leaderboard)]) == 1
    assert tree(leaderboard) == before
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no staging left behind
    monkeypatch.undo()
    assert main(["submit", str(submission), "--leaderboard", str(leaderboard)]) == 0
    merged = tree(leaderboard)
    assert any(name.startswith("submissions/sub/b/byol-avg2d_s-s0") for name in merged)
    inputs = json.loads(merged["leaderboard.json"])["metadata"]["inputs"]
    assert all(".staging" not in i["file"] for i in inputs)  # named as they are after the swap


def test_published_runs_resubmitted_under_new_ids_are_refused(tmp_path, capsys):
    leaderboard = board(tmp_path)
    submission = tmp_path / "sub"
    for published in sorted((leaderboard / "runs" / "b").glob("moco-*")):
        copy = submission / "b" / (published.name + "-mine")
        copy.mkdir(parents=True)
        result = json.loads((published / "result.json").read_text())
        result["run_id"] = copy.name
        result["digest"] = canonical_digest(result)
        (copy / "result.json").write_text(json.dumps(result))
    submittable(submission)
    assert main(["submit", str(submission), "--leaderboard", str(leaderboard), "--check-only"]) == 2
    err = capsys.readouterr().err
    assert err.count("already on the leaderboard; submit runs of your own") == 2


SMALL_SUITE = """\
suite: s
routes: {file: ROUTES, ids: ["1"]}
env: {name: highway, options: {image_size: 32}}
encoders: [ENCODER]
heads: [avg2d_s]
seeds: SEEDS
episode: {reward: {lane_invasion: -2.0, collision: COLLISION}}
budget: {episodes: 1}
"""


@pytest.mark.parametrize(("change", "message"), [
    ({"SEEDS": "[0, 1180591620717411303424]"}, "seeds[1]: "),
    ({"SEEDS": "[-1]"}, "seeds[0]: "),
    ({"COLLISION": ".nan"}, "episode.reward.collision: "),
    ({"ENCODER": "{name: random, options: {width: 100000}}"}, "'width' must be an integer in [1, 1024], got 100000"),
    ({"ROUTES": "same.xml"}, "its waypoints span 0 m"),
    ({"ROUTES": "far.xml"}, "beyond 100,000 m"),
])
def test_validate_refuses_what_run_cannot_run_in_one_message(tmp_path, capsys, change, message):
    (tmp_path / "same.xml").write_text('<routes><route id="1" town="T"><waypoint x="5" y="5" yaw="0"/>'
                                       '<waypoint x="5" y="5" yaw="0"/></route></routes>')
    (tmp_path / "far.xml").write_text('<routes><route id="1"><waypoint x="0" y="0" yaw="0"/>'
                                      '<waypoint x="1e10" y="0" yaw="0"/></route></routes>')
    assert (tmp_path / "far.xml").stat().st_size < 120
    values = {"ROUTES": "routes_training.xml", "ENCODER": "random", "SEEDS": "[0]", "COLLISION": "-30.0", **change}
    text = SMALL_SUITE
    for key, value in values.items():
        text = text.replace(key, value)
    (tmp_path / "s.yaml").write_text(text.replace('ids: ["1"]', 'ids: ["31"]') if values["ROUTES"]
                                     == "routes_training.xml" else text)
    assert main(["validate", str(tmp_path / "s.yaml")]) == 2
    assert message in capsys.readouterr().err


def test_digest_correct_but_inconsistent_results_are_refused_naming_the_field(tmp_path, capsys):
    for field, change, message in [
        ("env_steps", lambda r: r.__setitem__("env_steps", r["env_steps"] * 10), "env_steps is"),
        ("route", lambda r: r["episodes"][3].__setitem__("route_id", "99"), "episodes[3].route_id '99'"),
        ("reward", lambda r: r["episodes"][0].__setitem__("reward", 0.0) if r["episodes"][0]["reward"] else
         r["episodes"][0].__setitem__("reward", -5.0), "episodes[0].reward is"),
        ("steps", lambda r: r["episodes"][1].__setitem__("steps", 10**400), "episodes[1].steps"),
    ]:
        folder = write_run(tmp_path / field, "s", "random", "avg2d_s", 0, schema=2)
        result = json.loads((folder / "result.json").read_text())
        change(result)
        result["digest"] = canonical_digest(result)
        (folder / "result.json").write_text(json.dumps(result))
        (folder / "curves.csv").unlink()  # the curves would disagree too; the check named here comes first
        assert main(["report", str(tmp_path / field), "--out", str(tmp_path / f"r-{field}")]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err


def test_export_onnx_bounds_the_image_size(tmp_path, capsys):
    checkpoint = tmp_path / "c.pt"
    checkpoint.write_bytes(b"not read")
    assert main(["export-onnx", str(checkpoint), "--out", str(tmp_path / "e.onnx"), "--image-size", "100000"]) == 2
    assert "--image-size 100000: must be 16 to 1024" in one_error_line(capsys.readouterr().err)


def test_pretrain_data_that_is_a_fifo_and_a_png_folder_that_is_a_file_end_in_one_line(tmp_path, capsys):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    assert main(["pretrain", "--scheme", "moco", "--data", str(fifo), "--out", str(tmp_path / "m.pt")]) == 2
    assert "is neither a video file nor a folder" in one_error_line(capsys.readouterr().err)
    existing = tmp_path / "existing.png"
    existing.write_bytes(b"mine")
    assert main(["routes", "routes_training.xml", "--png", str(existing)]) == 2
    assert "is a file, not a folder" in one_error_line(capsys.readouterr().err)
    assert existing.read_bytes() == b"mine"
