"""``run --executor ray`` with a real local Ray: the same results as the local executor with workers
writing into ``--out`` (shared) or sending their files back (driver); a killed worker's task is retried;
a run whose retries are spent is reported while the others finish."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.cli_process import cli_command, cli_env
from tests.result_compare import run_folders, same_results

pytest.importorskip("ray")
pytestmark = [pytest.mark.ray, pytest.mark.slow]

# A corpus, one pretrained encoder (so a run waits on a pretraining task), a probe (so runs share one
# references task), a state control: every kind of task the executor makes.
SUITE = textwrap.dedent("""\
    suite: ray-test
    routes: {file: routes_training.xml, ids: ["31"]}
    env: {name: highway, options: {image_size: 32}}
    corpus: {dir: videos, hours: 0.005, image_size: 32, video_seconds: 6}
    encoders:
      - {name: random, options: {width: 8}}
      - {name: vae, options: {width: 8}, pretrain: {data: videos, steps: 2, batch_size: 4, num_workers: 0}}
    heads: [avg1d_s]
    controls: [{encoder: state, head: fc_s}]
    probe: {data: videos, clips: 16, supervised_steps: 5}
    algorithm: {name: ppo, options: {num_steps_per_env: 8, tensorboard: false}}
    seeds: [0]
    num_envs: 2
    budget: {env_steps: 128}
    evaluation: {max_steps: 10}
    resources: {cpus: 1}
    """)

# Runs long enough to be killed mid-way.
LONG = textwrap.dedent("""\
    suite: ray-kill
    routes: {file: routes_training.xml, ids: ["31"]}
    env: {name: highway, options: {image_size: 32}}
    encoders: [{name: random, options: {width: 8}}]
    heads: [avg1d_s]
    algorithm: {name: ppo, options: {num_steps_per_env: 16, tensorboard: false}}
    seeds: [0, 1]
    num_envs: 2
    budget: {env_steps: 1500}
    evaluation: {max_steps: 10}
    """)


def _cli(*args: str, cwd: Path, **env: str) -> subprocess.Popen:
    return subprocess.Popen(cli_command(*args), cwd=cwd, env=cli_env(**env), text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)


def _finish(process: subprocess.Popen, timeout: float = 400) -> tuple[int, str]:
    out, err = process.communicate(timeout=timeout)
    return process.returncode, out + err


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_ray_shared_and_driver_results_equal_the_local_executors(tmp_path):
    (tmp_path / "suite.yaml").write_text(SUITE)
    (tmp_path / "here").mkdir()
    (tmp_path / "here" / "suite.yaml").write_text(SUITE)
    code, log = _finish(_cli("run", "suite.yaml", "--out", "local", cwd=tmp_path / "here"))
    assert code == 0, log
    for mode in ("shared", "driver"):
        code, log = _finish(_cli("run", "suite.yaml", "--out", mode, "--executor", "ray", "--ray-results", mode,
                                 "--num-cpus", "2", cwd=tmp_path))
        assert code == 0, log
        assert "Traceback" not in log
        if mode == "shared":  # the corpus rendered as Ray tasks, two videos at a time: the local one's bytes
            assert "2 videos at a time" in " ".join(log.split()), log
            assert _files(tmp_path / "videos") == _files(tmp_path / "here" / "videos")
        assert "pretrain vae: done" in log and "probe references: done" in log
        assert "3 done, 0 running, 0 waiting, 0 queued, 0 failed" in log  # the progress display's last state
        assert ("every node reads the suite's inputs at these paths" in log) == (mode == "driver")
        assert len(run_folders(tmp_path / mode)) == 3
        assert same_results(tmp_path / "here" / "local", tmp_path / mode) == []
        # the pretrained checkpoint and the reference rows reached --out either way
        assert list((tmp_path / mode / "checkpoints").glob("vae-*.pt"))
        assert list((tmp_path / mode / "probes").glob("references-*.json"))
        assert (tmp_path / mode / "report" / "index.html").is_file()
    # a second time every run is finished: skipped, nothing submitted
    code, log = _finish(_cli("run", "suite.yaml", "--out", "driver", "--executor", "ray", "--ray-results",
                             "driver", "--num-cpus", "2", cwd=tmp_path))
    assert code == 0 and log.count("finished earlier, skipped") == 3, log


def _descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (its Ray's raylet and workers), from /proc."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # the process ended meanwhile
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found, todo = [], [pid]
    while todo:
        kids = children.get(todo.pop(), [])
        found += kids
        todo += kids
    return found


def _kill_one_run_task(process: subprocess.Popen, deadline_s: float = 240, once: Callable[[], bool] = lambda: True) -> int:
    """kill -9 the first worker of this test's Ray that is executing a run (process title ``ray::run_task``),
    once ``once()`` says so.

    Only the CLI's own descendants: a Ray of another job on the machine (a board) keeps its workers."""
    end = time.monotonic() + deadline_s
    while time.monotonic() < end and process.poll() is None:
        if not once():
            time.sleep(0.1)
            continue
        found = []
        for pid in _descendants(process.pid):
            try:
                if Path(f"/proc/{pid}/cmdline").read_bytes().startswith(b"ray::run_task"):
                    found.append(pid)
            except OSError:
                continue
        if found:
            time.sleep(2)  # inside the run, not at its first line
            os.kill(int(found[0]), signal.SIGKILL)
            return int(found[0])
        time.sleep(0.5)
    raise AssertionError("no Ray worker ever ran a run task")


def test_a_killed_worker_is_retried_resumes_from_its_save_and_gives_the_local_results(tmp_path):
    import torch

    (tmp_path / "suite.yaml").write_text(LONG)
    process = _cli("run", "suite.yaml", "--out", "out", "--executor", "ray", "--max-retries", "1",
                   "--num-cpus", "2", cwd=tmp_path, OFFENC_BENCH_SAVE_EVERY_S="0")

    def saved_a_few_iterations() -> bool:
        for state in (tmp_path / "out").rglob("resume/state.pt"):
            try:
                if torch.load(state, weights_only=True)["iteration"] >= 5:
                    return True
            except (OSError, RuntimeError, EOFError):  # replaced while being read
                continue
        return False

    _kill_one_run_task(process, once=saved_a_few_iterations)
    code, log = _finish(process)
    assert code == 0, log
    assert len(run_folders(tmp_path / "out")) == 2
    resumed = [r for r in (json.loads(f.read_text()) for f in (tmp_path / "out").glob("*/*/result.json"))
               if "resumed_from" in r["provenance"]]
    assert resumed and resumed[0]["provenance"]["resumed_from"]["iteration"] >= 5, log
    code, log = _finish(_cli("run", "suite.yaml", "--out", "local", cwd=tmp_path))
    assert code == 0, log
    assert same_results(tmp_path / "local", tmp_path / "out") == []


def test_a_run_whose_retries_are_spent_is_reported_and_the_others_finish(tmp_path):
    (tmp_path / "suite.yaml").write_text(LONG)
    process = _cli("run", "suite.yaml", "--out", "out", "--executor", "ray", "--max-retries", "0",
                   "--num-cpus", "2", cwd=tmp_path)
    _kill_one_run_task(process)
    code, log = _finish(process)
    assert code == 1, log
    assert "1 run(s) failed" in log and "its worker process died" in log and "--max-retries" in log
    assert "Traceback" not in log
    assert len(run_folders(tmp_path / "out")) == 1  # the other run finished, and is in the table
    assert (tmp_path / "out" / "leaderboard.md").is_file()
    # the same command again redoes only the failed run
    code, log = _finish(_cli("run", "suite.yaml", "--out", "out", "--executor", "ray", "--num-cpus", "2",
                             cwd=tmp_path))
    assert code == 0 and log.count("finished earlier, skipped") == 1, log
    assert len(run_folders(tmp_path / "out")) == 2


def test_ray_only_flags_need_the_ray_executor(tmp_path, capsys):
    from offenc_bench.cli import main

    (tmp_path / "suite.yaml").write_text(LONG)
    assert main(["run", str(tmp_path / "suite.yaml"), "--out", str(tmp_path / "o"), "--max-parallel", "2"]) == 2
    assert "need --executor ray" in capsys.readouterr().err
    assert main(["run", str(tmp_path / "suite.yaml"), "--out", str(tmp_path / "o"), "--executor", "ray",
                 "--max-parallel", "0"]) == 2
    assert "--max-parallel 0: must be at least 1" in capsys.readouterr().err


def test_address_connects_to_a_running_cluster(tmp_path):
    """``--address`` joins a cluster started apart from the run (a one-machine head, stopped by ending its
    own process group: ``ray stop`` would end every Ray on the machine)."""
    ray_cli = Path(sys.executable).with_name("ray")
    env = cli_env(RAY_USAGE_STATS_ENABLED="0")
    head = subprocess.Popen([str(ray_cli), "start", "--head", "--block", "--num-cpus", "2", "--include-dashboard",
                             "false", "--port", "6391", "--temp-dir", tempfile.mkdtemp(prefix="ray", dir="/tmp")],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        for line in head.stdout:  # ready once it says so
            if "Ray runtime started" in line:
                break
        assert head.poll() is None, "the Ray head did not start"
        (tmp_path / "suite.yaml").write_text(LONG.replace("env_steps: 1500", "env_steps: 256"))
        code, log = _finish(_cli("run", "suite.yaml", "--out", "out", "--executor", "ray", "--address",
                                 "127.0.0.1:6391", cwd=tmp_path))
        assert code == 0, log
        assert len(run_folders(tmp_path / "out")) == 2 and "Started a local Ray instance" not in log
        # a run no node of the cluster can hold is refused before anything is submitted (Ray would wait)
        code, log = _finish(_cli("run", "suite.yaml", "--out", "gpu", "--executor", "ray", "--address",
                                 "127.0.0.1:6391", "--gpus-per-run", "1", cwd=tmp_path))
        assert code == 1 and "no node of the Ray cluster can run a run task" in log, log
        assert "Traceback" not in log and not list((tmp_path / "gpu").glob("*/*/result.json"))
    finally:
        os.killpg(head.pid, signal.SIGTERM)
        head.wait(timeout=60)


def test_task_devices_and_infrastructure_errors_without_a_cluster():
    """What a task runs on (a zero-GPU task never looks for CUDA) and which failures Ray retries."""
    import errno

    import torch

    from offenc_bench.rl.env_worker import EnvWorkerDied, EnvWorkerError
    from offenc_bench.run.execution.ray_executor import infrastructure_cause, task_device

    assert task_device("auto", 0) == "cpu" and task_device("cpu", 0.5) == "cpu"
    with pytest.raises(ValueError, match="resources give each task no GPU"):
        task_device("cuda:1", 0)
    if torch.cuda.is_available():
        assert task_device("auto", 0.25) == "cuda"
    assert infrastructure_cause(torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate"))
    assert "killed by SIGKILL" in infrastructure_cause(EnvWorkerDied("the env worker (pid 7) was killed by SIGKILL"))
    assert "ESTALE" in infrastructure_cause(OSError(errno.ESTALE, "Stale file handle"))
    for ours in (ValueError("bad option"), FileNotFoundError(errno.ENOENT, "no such file"),
                 EnvWorkerError("env worker failed: KeyError: 'route_id'")):
        assert infrastructure_cause(ours) is None


# A pretraining long enough to be killed mid-way, with a run that waits on it.
PRETRAIN = textwrap.dedent("""\
    suite: ray-pretrain-kill
    routes: {file: routes_training.xml, ids: ["31"]}
    env: {name: highway, options: {image_size: 32}}
    corpus: {dir: videos, hours: 0.005, image_size: 32, video_seconds: 6}
    encoders:
      - {name: vae, options: {width: 8}, pretrain: {data: videos, steps: 36, batch_size: 4, num_workers: 0,
                                                    checkpoint_every: 5}}
    heads: [avg1d_s]
    algorithm: {name: ppo, options: {num_steps_per_env: 8, tensorboard: false}}
    seeds: [0]
    num_envs: 2
    budget: {env_steps: 32}
    evaluation: {max_steps: 10}
    resources: {cpus: 1}
    """)


def test_driver_mode_pretraining_resumes_on_another_node_from_the_state_the_driver_kept(tmp_path):
    """Killed after its state reached the driver's --out, with its node's scratch gone (as if the retry
    landed on another node), the pretraining resumes from the kept state and continues its curve."""
    import shutil

    import torch

    (tmp_path / "suite.yaml").write_text(PRETRAIN)
    out = tmp_path / "driver"
    # one CPU: the pretraining and its run go one after the other anyway, and the other pytest worker's
    # tests keep the second core
    process = _cli("run", "suite.yaml", "--out", "driver", "--executor", "ray", "--ray-results", "driver",
                   "--max-retries", "1", "--num-cpus", "1", cwd=tmp_path)
    end = time.monotonic() + 300
    kept, history = None, None
    while kept is None and time.monotonic() < end and process.poll() is None:
        for state in out.glob("checkpoints/vae-*.state.pt"):
            try:
                saved = torch.load(state, weights_only=True)
            except (OSError, RuntimeError, EOFError):  # replaced while being read
                continue
            if saved["step"] >= 10:
                kept, history = state, saved["history"]
        time.sleep(0.2)
    assert kept is not None, "the driver never wrote a pretraining resume state into --out"
    workers = [pid for pid in _descendants(process.pid)
               if Path(f"/proc/{pid}/cmdline").exists()
               and Path(f"/proc/{pid}/cmdline").read_bytes().startswith(b"ray::pretrain_task")]
    assert workers, "no Ray worker was pretraining"
    os.kill(workers[0], signal.SIGKILL)
    stem = kept.name.removesuffix(".state.pt")
    # the retry finds no state of its node's own, as on another node
    for scratch in Path(tempfile.gettempdir(), "offenc-bench-ray").glob("*/checkpoints"):
        if any(scratch.glob(f"{stem}*")):
            shutil.rmtree(scratch)
    code, log = _finish(process)
    assert code == 0, log
    assert not list(out.glob("checkpoints/*.state.pt")), "the spent resume state was left in --out"
    [checkpoint] = out.glob(f"checkpoints/{stem}.pt")
    summary = torch.load(checkpoint, weights_only=True)["summary"]
    start = summary["resumed_from_step"]
    assert start >= 10, summary
    # the curve continued from a state the driver kept: one row per step, and up to the resume the very
    # losses that state held (a fresh start would have redrawn them)
    rows = list(csv.DictReader((out / "checkpoints" / f"{stem}.losses.csv").open()))
    assert [int(r["step"]) for r in rows] == list(range(1, 37))
    kept_losses = [float(v) for v in history["loss"]]
    assert [float(r["loss"]) for r in rows[:len(kept_losses)]] == pytest.approx(kept_losses, rel=1e-6)
    assert start >= len(kept_losses)
    assert len(run_folders(out)) == 1
