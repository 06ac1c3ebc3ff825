"""Nothing lost when the driver dies: ``kill -9`` of ``offenc-bench run`` mid-suite, then the same command
again, gives results equal (apart from timing and provenance) to an uninterrupted run, and no partial
``result.json`` exists at any time; a run killed after it saved its state continues from that save."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import textwrap
import time
from pathlib import Path

import pytest

from tests.cli_process import cli_command, cli_env
from tests.result_compare import same_results

pytestmark = pytest.mark.slow

SUITE = textwrap.dedent("""\
    suite: kill-test
    routes: {file: routes_training.xml, ids: ["31"]}
    env: {name: highway, options: {image_size: 32}}
    encoders: [{name: random, options: {width: 8}}]
    heads: [avg1d_s]
    controls: [{encoder: state, head: fc_s}]
    algorithm: {name: ppo, options: {num_steps_per_env: 16, tensorboard: true}}
    seeds: [0, 1]
    num_envs: 2
    budget: {env_steps: 800}
    evaluation: {max_steps: 10}
    """)


def _run(tmp_path: Path, out: str) -> subprocess.Popen:
    return subprocess.Popen(cli_command("run", "suite.yaml", "--out", out), cwd=tmp_path, env=cli_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _every_result_is_whole(out: Path) -> int:
    """Parse every result.json now under ``out`` (a partial one would not parse); how many there are."""
    found = list(out.glob("*/*/result.json"))
    for file in found:
        json.loads(file.read_text())
    return len(found)


def test_kill_9_of_the_driver_then_the_same_command_gives_the_uninterrupted_results(tmp_path):
    (tmp_path / "suite.yaml").write_text(SUITE)
    whole = _run(tmp_path, "whole")
    assert whole.wait(timeout=300) == 0, whole.stderr.read()

    process = _run(tmp_path, "killed")
    end = time.monotonic() + 300
    while _every_result_is_whole(tmp_path / "killed") < 2:  # two runs done, the third under way
        assert process.poll() is None and time.monotonic() < end, "the suite ended before it could be killed"
        time.sleep(0.05)
    time.sleep(1.0)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    done = _every_result_is_whole(tmp_path / "killed")
    assert 2 <= done < 4  # killed mid-suite, no partial file
    interrupted = [f for f in (tmp_path / "killed" / "kill-test").iterdir() if not (f / "result.json").exists()]

    again = _run(tmp_path, "killed")
    _, err = again.communicate(timeout=300)
    assert again.returncode == 0, err
    assert err.count("finished earlier, skipped") == done
    assert same_results(tmp_path / "whole", tmp_path / "killed") == []
    # the redone run's TensorBoard folder holds its new curve only, not the killed attempt's beside it
    for folder in interrupted:
        assert len(list((folder / "tensorboard").rglob("events.out.tfevents.*"))) == 1


RESUMABLE = textwrap.dedent("""\
    suite: resume-test
    routes: {file: routes_training.xml, ids: ["31"]}
    env: {name: ENV, options: {image_size: 32}}
    encoders: [{name: random, options: {width: 8}}]
    heads: [avg1d_s]
    algorithm: {name: ppo, options: {num_steps_per_env: 16, tensorboard: false}}
    seeds: [0]
    num_envs: 2
    budget: {env_steps: 640}
    evaluation: {max_steps: 10}
    """)


def test_a_run_killed_halfway_resumes_from_its_last_save_with_the_uninterrupted_episodes(tmp_path):
    """On the boards' env (the highway env replays exactly too: docs/measurements.md, 2026-12-24)."""
    env = "bullet"
    import torch

    (tmp_path / "suite.yaml").write_text(RESUMABLE.replace("ENV", env))
    saving = {**cli_env(), "OFFENC_BENCH_SAVE_EVERY_S": "0"}  # a save after every iteration (32 env steps)

    def start(out: str) -> subprocess.Popen:
        return subprocess.Popen(cli_command("run", "suite.yaml", "--out", out), cwd=tmp_path, env=saving,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)

    whole = start("whole")
    assert whole.wait(timeout=300) == 0, whole.stderr.read()
    assert not list((tmp_path / "whole").rglob("state.pt"))  # a finished run keeps no resume state

    killed = start("killed")
    end = time.monotonic() + 300
    while True:  # kill -9 once the run has saved past half of its 20 iterations
        states = list((tmp_path / "killed").rglob("resume/state.pt"))
        if states and torch.load(states[0], weights_only=True)["iteration"] >= 10:
            break
        assert killed.poll() is None and time.monotonic() < end, "the run ended before it could be killed"
        time.sleep(0.05)
    os.killpg(killed.pid, signal.SIGKILL)
    killed.wait()

    again = start("killed")
    _, err = again.communicate(timeout=300)
    assert again.returncode == 0, err
    assert same_results(tmp_path / "whole", tmp_path / "killed") == []
    result = json.loads(next((tmp_path / "killed").glob("*/*/result.json")).read_text())
    assert result["provenance"]["resumed_from"]["iteration"] >= 10  # the rerun did at most half the work
    assert result["provenance"]["resumed_from"]["env_steps"] >= 320
