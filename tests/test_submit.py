"""offenc-bench submit: a third party's runs are checked against the published leaderboard, then merged."""

from __future__ import annotations

import json
import shutil
import textwrap

import pytest

from offenc_bench.cli import main

SUITE = textwrap.dedent("""\
    suite: board
    routes: {file: routes_training.xml, ids: ["31"]}
    env: {name: highway, options: {image_size: 32}}
    episode: {max_steps: 20}
    encoders: [{name: random, options: {width: 8}}]
    heads: [avg1d_s]
    algorithm: {name: ppo, options: {num_steps_per_env: 16}}
    seeds: [0, 1]
    num_envs: 2
    budget: {episodes: 3}
    evaluation: {max_steps: 20}
    """)


@pytest.fixture(scope="module")
def board(tmp_path_factory, one_torch_thread):
    """A published leaderboard (our runs of the suite) and a third party's runs of a new encoder entry."""
    root = tmp_path_factory.mktemp("submit")
    (root / "suite.yaml").write_text(SUITE)
    assert main(["run", str(root / "suite.yaml"), "--out", str(root / "ours")]) == 0
    leaderboard = root / "leaderboard"
    shutil.copytree(root / "ours" / "board", leaderboard / "runs" / "board")
    theirs = ["--set", "encoders=[{name: random, options: {width: 4}}]"]
    assert main(["run", str(root / "suite.yaml"), "--out", str(root / "theirs"), *theirs]) == 0
    assert main(["run", str(root / "suite.yaml"), "--out", str(root / "one-seed"), *theirs,
                 "--set", "seeds=[0]"]) == 0
    assert main(["run", str(root / "suite.yaml"), "--out", str(root / "longer"), *theirs,
                 "--set", "budget.episodes=4"]) == 0
    assert main(["run", str(root / "suite.yaml"), "--out", str(root / "own-rate"), *theirs,
                 "--set", "algorithm.head_options=[{heads: avg1d_s, options: {learning_rate: 0.01}}]"]) == 0
    return root, leaderboard


def test_a_complete_submission_is_merged_and_the_report_rebuilt(board, tmp_path, capsys):
    root, published = board
    leaderboard = tmp_path / "leaderboard"
    shutil.copytree(published, leaderboard)
    assert main(["submit", str(root / "theirs" / "board"), "--leaderboard", str(leaderboard),
                 "--name", "lab-a"]) == 0
    assert "2 runs of 1 entries pass the checks against 2 published runs" in capsys.readouterr().out
    assert len(list((leaderboard / "submissions" / "lab-a").rglob("result.json"))) == 2
    table = (leaderboard / "leaderboard.md").read_text()
    assert "random[width=4]" in table and "random[width=8]" in table
    assert (leaderboard / "index.html").is_file()
    # the same name again needs --replace
    assert main(["submit", str(root / "theirs" / "board"), "--leaderboard", str(leaderboard),
                 "--name", "lab-a"]) == 2
    assert "--replace" in capsys.readouterr().err
    assert main(["submit", str(root / "theirs" / "board"), "--leaderboard", str(leaderboard),
                 "--name", "lab-a", "--replace"]) == 0


def refused(capsys, *argv) -> str:
    assert main(["submit", *argv]) == 2
    return capsys.readouterr().err


def test_only_the_runs_of_the_suite_as_last_run_are_submitted(board, tmp_path, capsys):
    root, published = board
    leaderboard, folder = tmp_path / "leaderboard", tmp_path / "rerun"
    shutil.copytree(published, leaderboard)
    shutil.copytree(root / "theirs" / "board", folder)
    # a run of an earlier version of the suite (another budget) left in the folder is not submitted
    [stale] = (root / "longer" / "board").glob("random-*-s0-*")
    shutil.copytree(stale, folder / stale.name)
    assert main(["submit", str(folder), "--leaderboard", str(leaderboard), "--name", "lab-b"]) == 0
    assert "2 runs of 1 entries pass the checks" in capsys.readouterr().out
    (folder / "runs.txt").write_text("random-avg1d_s-s0-0000000000\n")
    message = " ".join(refused(capsys, str(folder), "--leaderboard", str(leaderboard), "--name", "lab-c").split())
    assert "runs.txt: lists runs with no directory beside it: random-avg1d_s-s0-0000000000" in message
    (folder / "runs.txt").unlink()  # without the manifest every run in the folder counts, the stale one too
    assert "budget" in refused(capsys, str(folder), "--leaderboard", str(leaderboard), "--name", "lab-c")


def test_missing_seeds_are_refused(board, capsys):
    root, leaderboard = board
    err = refused(capsys, str(root / "one-seed"), "--leaderboard", str(leaderboard), "--check-only")
    assert "random x avg1d_s: seeds [1] missing (the leaderboard has seeds [0, 1]" in err


def test_another_experiment_is_refused_with_the_difference(board, capsys):
    root, leaderboard = board
    err = refused(capsys, str(root / "longer"), "--leaderboard", str(leaderboard), "--check-only")
    assert "not the leaderboard's experiment (suite 'board'): budget.episodes: 3 vs 4" in err


def test_a_head_trained_with_other_head_options_is_refused(board, capsys):
    # not a difference of the experiment (head_options belong to the head's entry), but of the head
    root, leaderboard = board
    err = " ".join(refused(capsys, str(root / "own-rate"), "--leaderboard", str(leaderboard), "--check-only").split())
    assert ("head 'avg1d_s' trained with head_algorithm_options {\"learning_rate\": 0.01}, the leaderboard's "
            "runs of it with {} (the suite's algorithm.head_options)") in err
    assert "not the leaderboard's experiment" not in err


def test_runs_already_on_the_leaderboard_are_refused(board, capsys):
    root, leaderboard = board
    err = refused(capsys, str(root / "ours"), "--leaderboard", str(leaderboard), "--check-only")
    assert "is already on the leaderboard" in err


def test_a_tampered_result_is_refused_naming_the_file(board, tmp_path, capsys):
    root, leaderboard = board
    forged = tmp_path / "forged"
    shutil.copytree(root / "theirs", forged)
    file = sorted(forged.rglob("result.json"))[0]
    data = json.loads(file.read_text())
    data["records"][0]["scores"]["score_route"] = 100.0
    data["records"][0]["scores"]["score_composed"] = 100.0
    file.write_text(json.dumps(data))
    err = refused(capsys, str(forged), "--leaderboard", str(leaderboard), "--check-only")
    assert str(file) in err and "digest" in err
