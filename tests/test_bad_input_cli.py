"""Bad input, as a user meets it: each case runs ``offenc-bench``'s command line and must end with exit 2
(130 for Ctrl-C), one message naming the path or field and the fix, no traceback, and no lost work.

A case runs the console script's ``main`` in this process (its exit code, stdout and stderr, in the case's
folder) unless it needs a process of its own: Ctrl-C, a plugin environment (``PYTHONPATH``), or warnings,
which Python shows once per process. A child costs seconds of imports; ``main`` is what the child runs."""

from __future__ import annotations

import contextlib
import io
import json
import os
import pickle
import re
import signal
import subprocess
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.cli_process import cli_command, cli_env

SUITE = textwrap.dedent("""\
    suite: bad-input
    routes: {file: routes_training.xml, ids: ["31"]}
    env: {name: highway, options: {image_size: 32}}
    episode: {max_steps: 10}
    encoders: [{name: random, options: {width: 8}}]
    heads: [avg1d_s]
    algorithm: {name: ppo, options: {num_steps_per_env: 8}}
    seeds: [0]
    num_envs: 2
    budget: {episodes: 1}
    evaluation: {max_steps: 10}
    """)


def cli(tmp_path: Path, *args: str, timeout: float = 300, child: bool = False,
        **env: str) -> subprocess.CompletedProcess:
    """``offenc-bench ARGS`` in ``tmp_path``: ``main`` here, or a child process (``child``, or any ``env``)."""
    if child or env:
        return subprocess.run(cli_command(*args), cwd=tmp_path, env=cli_env(**env), capture_output=True,
                              text=True, timeout=timeout)
    from offenc_bench.cli import main

    out, err, before = io.StringIO(), io.StringIO(), Path.cwd()
    os.chdir(tmp_path)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main(list(args))
    finally:
        os.chdir(before)
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())


def refused(done: subprocess.CompletedProcess, *words: str, code: int = 2) -> str:
    """The child's stderr, once it is known to be one clean refusal holding ``words``."""
    err = done.stderr
    assert done.returncode == code, (done.returncode, err[-2000:])
    assert "Traceback" not in err and "Traceback" not in done.stdout, err[-3000:]
    for word in words:
        assert word in err, (word, err)
    return err


@pytest.fixture
def suite(tmp_path: Path) -> Path:
    (tmp_path / "suite.yaml").write_text(SUITE)
    return tmp_path / "suite.yaml"


# -- outputs that cannot be written are found before any work ----------------------------------------------


@pytest.mark.parametrize("command", [
    ["run", "suite.yaml"], ["report", "."], ["make-videos", "--hours", "0.01"],
])
def test_an_output_that_is_a_file_is_refused_first(tmp_path, suite, command):
    (tmp_path / "taken").write_text("a file")
    refused(cli(tmp_path, *command, "--out", "taken"), "--out taken: is a file, not a folder")


@pytest.mark.parametrize("command", [["run", "suite.yaml"], ["report", "."], ["make-videos", "--hours", "0.01"]])
def test_an_output_on_a_file_system_that_refuses_writes_is_refused_first(tmp_path, suite, command):
    # /proc refuses new folders whoever asks (permission bits mean nothing to root, which CI may be)
    refused(cli(tmp_path, *command, "--out", "/proc/offenc-bench-test/out"),
            "--out /proc/offenc-bench-test/out: cannot write there", "choose a folder you can write to")


def test_pretrain_to_an_unwritable_file_fails_before_its_first_step(tmp_path):
    corpus = tmp_path / "corpus"
    assert cli(tmp_path, "make-videos", "--out", str(corpus), "--hours", "0.004", "--image-size", "32").returncode == 0
    started = time.perf_counter()
    done = cli(tmp_path, "pretrain", "--scheme", "moco", "--data", str(corpus), "--out", "/proc/nope/moco.pt",
               "--steps", "100000")
    refused(done, "--out /proc/nope/moco.pt: its folder /proc/nope: cannot write there")
    assert time.perf_counter() - started < 60  # refused, not trained for 100,000 steps first
    (tmp_path / "a-folder").mkdir()
    refused(cli(tmp_path, "pretrain", "--scheme", "moco", "--data", str(corpus), "--out", "a-folder"),
            "--out a-folder: is a folder; give the file to write")


# -- plain mistakes -------------------------------------------------------------------------------------------


def test_a_missing_onnx_file_names_the_option(tmp_path, suite):
    suite.write_text(SUITE.replace("{name: random, options: {width: 8}}", "{name: onnx, options: {path: no.onnx}}"))
    refused(cli(tmp_path, "validate", "suite.yaml"), "suite.yaml:5: encoders[0]",
            "ONNX encoder file no.onnx not found", "fix the encoder's options.path")


@pytest.mark.parametrize(("args", "message"), [
    (["--hours", "-1"], "hours must be a positive number, got -1.0"),
    (["--hours", "0.01", "--video-seconds", "2"], "video_seconds must be at least 5.0, got 2.0"),
    (["--hours", "0.01", "--image-size", "7"], "image_size must be an even integer in [16, 512]"),
])
def test_make_videos_refuses_bad_values_in_one_line(tmp_path, args, message):
    err = refused(cli(tmp_path, "make-videos", "--out", "corpus", *args), message)
    assert err.count("\n") == 1


def test_a_bad_set_key_is_blamed_on_the_set_not_on_a_line(tmp_path, suite):
    err = refused(cli(tmp_path, "validate", "suite.yaml", "--set", "budget.episods=3"),
                  "suite.yaml (--set budget.episods): budget.episods: unknown key 'episods'")
    assert "suite.yaml:1" not in err


@pytest.mark.slow
def test_ctrl_c_ends_in_one_line_exit_130_and_the_same_command_resumes(tmp_path, suite):
    suite.write_text(SUITE.replace("budget: {episodes: 1}", "budget: {env_steps: 3000}")  # long enough to catch
                     .replace("{num_steps_per_env: 8}", "{num_steps_per_env: 16, tensorboard: true}"))
    # Ctrl-C as a terminal delivers it: a test runner started in the background (`cmd &` in a script) has
    # SIGINT ignored, which its children would inherit; the child gets the default disposition back.
    child = subprocess.Popen(cli_command("run", "suite.yaml", "--out", "out"), cwd=tmp_path, env=cli_env(),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 240
    while not list((tmp_path / "out").glob("bad-input/*/tensorboard/events.out.tfevents.*")) \
            and time.monotonic() < deadline:
        time.sleep(0.05)  # wait until the run is training (its TensorBoard file exists)
    child.send_signal(signal.SIGINT)
    _, err = child.communicate(timeout=120)
    assert child.returncode == 130, err[-2000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    assert "interrupted; rerun the same command to resume" in err
    [run] = [p for p in (tmp_path / "out" / "bad-input").iterdir() if p.is_dir()]
    assert not (run / "result.json").exists()
    # the same command again: the interrupted run is redone from its start, its partial log replaced
    done = cli(tmp_path, "run", "suite.yaml", "--out", "out")
    assert done.returncode == 0, done.stderr[-2000:]
    assert (run / "result.json").is_file()
    assert len(list((run / "tensorboard").rglob("events.out.tfevents.*"))) == 1


# -- checkpoints: refused in our own words --------------------------------------------------------------------


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("touch pwned",))


@pytest.mark.parametrize("kind", ["random bytes", "a pickle that runs code", "a torch file of other objects"])
def test_a_bad_checkpoint_is_refused_without_unsafe_advice(tmp_path, suite, kind):
    bad = tmp_path / "bad.pt"
    if kind == "random bytes":
        bad.write_bytes(os.urandom(300))
    elif kind == "a pickle that runs code":
        bad.write_bytes(pickle.dumps({"state_dict": _RunsCode()}))
    else:
        import fractions

        torch.save({"state_dict": fractions.Fraction(1, 3)}, bad)
    suite.write_text(SUITE.replace("{name: random, options: {width: 8}}",
                                   "{name: moco, options: {width: 8}, checkpoint: bad.pt}"))
    err = refused(cli(tmp_path, "validate", "suite.yaml"), "bad.pt")
    assert "weights_only=False" not in err and "weights_only` set to `False" not in err
    assert "file an issue" not in err.lower() and not (tmp_path / "pwned").exists()
    expected = "objects outside the allowed set (fractions.Fraction)" if kind.startswith("a torch") else \
        "not a torch"
    assert expected in err


def test_a_bad_resume_state_suggests_restart(tmp_path):
    corpus = tmp_path / "corpus"
    assert cli(tmp_path, "make-videos", "--out", str(corpus), "--hours", "0.004", "--image-size", "32").returncode == 0
    (tmp_path / "moco.state.pt").write_bytes(os.urandom(200))
    refused(cli(tmp_path, "pretrain", "--scheme", "moco", "--data", str(corpus), "--out", "moco.pt",
                "--steps", "2", "--set", "width=8", "--set", "batch_size=4"),
            "moco.state.pt", "offenc-bench pretrain --restart")


# -- results: a digest cannot be bypassed -------------------------------------------------------------------


def test_report_refuses_a_version_2_result_set_back_to_version_1(tmp_path, suite):
    assert cli(tmp_path, "run", "suite.yaml", "--out", "out").returncode == 0
    [file] = (tmp_path / "out" / "bad-input").glob("*/result.json")
    data = json.loads(file.read_text())
    data["schema_version"] = 1
    del data["digest"]
    data["summary"]["reward"] = 100.0
    file.write_text(json.dumps(data))
    refused(cli(tmp_path, "report", "out/bad-input", "--out", "rep"),
            "schema_version is 1, but the file holds version-2 fields")


# -- plugins: broken ones are diagnosed, not fatal -----------------------------------------------------------


def _fake_distribution(tmp_path: Path) -> dict[str, str]:
    """A distribution on PYTHONPATH with a plugin that clashes with a built-in name, one that fails to import,
    and one that warns as it loads."""
    site = tmp_path / "site"
    info = site / "fake_plugins-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: fake-plugins\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[offenc_bench]\nclash = fake_clash\nbroken = fake_broken\n"
                                           "warns = fake_warns\n")
    (site / "fake_clash.py").write_text(textwrap.dedent("""\
        from offenc_bench import EncoderSpec, hookimpl

        @hookimpl
        def register_encoders(register):
            register(EncoderSpec(name="random", build=lambda **o: None, description="a clash"))
        """))
    (site / "fake_broken.py").write_text("import no_such_module_anywhere\n")
    (site / "fake_warns.py").write_text("import warnings\nwarnings.warn('a library said something', UserWarning)\n")
    return {"PYTHONPATH": str(site)}


def test_plugins_lists_a_clash_and_a_failure_where_every_other_command_stops(tmp_path, suite):
    env = _fake_distribution(tmp_path)
    listing = cli(tmp_path, "plugins", "--json", **env)
    assert listing.returncode == 1 and "Traceback" not in listing.stderr
    data = json.loads(listing.stdout)
    assert {"encoder", "head", "env", "algorithm"} <= {p["kind"] for p in data["plugins"]}
    assert [f["plugin"] for f in data["failed"]] == ["broken"]
    assert "no_such_module_anywhere" in data["failed"][0]["error"]
    assert len(data["conflicts"]) == 1 and "'random' is registered twice" in data["conflicts"][0]
    table = cli(tmp_path, "plugins", **env)
    assert table.returncode == 1 and "conflict:" in table.stderr and "failed:" in table.stderr
    refused(cli(tmp_path, "validate", "suite.yaml", **env), "'random' is registered twice",
            "offenc-bench plugins")


def test_warnings_print_as_one_line_each(tmp_path, suite):
    env = _fake_distribution(tmp_path)
    (tmp_path / "site" / "fake_plugins-0.1.dist-info" / "entry_points.txt").write_text(
        "[offenc_bench]\nwarns = fake_warns\n")
    done = cli(tmp_path, "plugins", **env)
    assert done.returncode == 0, done.stderr
    [line] = [x for x in done.stderr.splitlines() if "a library said something" in x]
    assert line.startswith("warning: UserWarning: a library said something (fake_warns.py:2)")
    assert "warnings.warn(" not in done.stderr  # no source line echoed


def test_damaged_frames_cost_their_clips_and_nothing_left_is_exit_2(tmp_path):
    from tests.test_data import index_frames, write_frames

    data = tmp_path / "drives"
    write_frames(data / "good", np.concatenate([index_frames(40, 0), index_frames(40, 1)]))
    (data / "good" / "frame7.png").write_bytes(b"\x89PNG truncated")
    train = ("pretrain", "--scheme", "moco", "--data", str(data), "--steps", "2",
             "--set", "image_size=16", "--set", "batch_size=4", "--set", "num_workers=0")
    done = cli(tmp_path, *train, "--out", "moco.pt", child=True)  # a warning: its own process
    assert done.returncode == 0, done.stderr[-3000:]
    assert "Traceback" not in done.stderr
    [line] = [x for x in done.stderr.splitlines() if "did not decode" in x]
    assert line == f"warning: video {data / 'good'}: 1 of 80 frames did not decode (7); clips avoid them"
    assert (tmp_path / "moco.pt").is_file()
    for k in range(1, 80, 2):  # every other frame: no stretch long enough for a pair
        (data / "good" / f"frame{k}.png").write_bytes(b"")
    refused(cli(tmp_path, *train, "--out", "moco2.pt"),
            f"--data: pretraining data '{data}': no video has a run of",
            "have frames that do not decode); lower stride, frames, blocks or min_gap, or replace the damaged")
    assert not (tmp_path / "moco2.pt").exists()


def test_a_partly_decodable_mp4_is_trained_on_around_its_damage(tmp_path):
    from tests.test_data import damage, index_frames, write_video

    data = tmp_path / "videos"
    data.mkdir()
    write_video(data / "a.mp4", index_frames(40, 0))
    damage(data / "a.mp4", 0.4, 0.5)
    done = cli(tmp_path, "pretrain", "--scheme", "moco", "--data", str(data), "--steps", "2", "--out", "moco.pt",
               "--set", "image_size=16", "--set", "batch_size=4", "--set", "num_workers=1", "--set", "stride=1",
               child=True)  # a warning: its own process
    assert done.returncode == 0, done.stderr[-3000:]
    assert "Traceback" not in done.stderr
    [line] = [x for x in done.stderr.splitlines() if "did not decode" in x]
    assert re.fullmatch(rf"warning: video {re.escape(str(data / 'a.mp4'))}: \d+ of 40 frames did not decode "
                        r"\(\d+-\d+\); clips avoid them", line), line
    assert (tmp_path / "moco.pt").is_file()
