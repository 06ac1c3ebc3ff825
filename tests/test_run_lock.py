"""Two `run` processes on one `--out`: the second is refused at once, naming the first's pid, while the
first is alive; shards of one suite are different jobs and run side by side (tests/test_shards.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import textwrap
import time

from offenc_bench.cli import main
from offenc_bench.locking import OutputBusyError, held_alone, lock_file
from tests.cli_process import cli_command, cli_env

LONG = textwrap.dedent("""\
    suite: lock
    routes: {file: routes_training.xml, ids: ["31"]}
    env: {name: highway, options: {image_size: 32}}
    encoders: [{name: random, options: {width: 8}}]
    heads: [avg1d_s]
    algorithm: {name: ppo, options: {num_steps_per_env: 16, tensorboard: false}}
    seeds: [0]
    num_envs: 2
    budget: {env_steps: 100000}
    evaluation: {max_steps: 10}
    """)


def test_held_alone_refuses_a_second_holder_and_frees_the_lock_after(tmp_path):
    target = tmp_path / "suite" / "run"
    with held_alone(target, "suite", "use another folder"):
        assert f"process {os.getpid()}" in lock_file(target).read_text()
        # flock is per open file: a second open in this process is refused like another process would be
        try:
            with held_alone(target, "suite", "use another folder"):
                raise AssertionError("the lock was taken twice")
        except OutputBusyError as err:
            assert str(err) == f"suite: process {os.getpid()} on {os.uname().nodename} is running it now; use another folder"
    with held_alone(target, "suite", "use another folder"):  # released: free again
        pass


def test_a_second_run_on_the_same_out_is_refused_while_the_first_runs(tmp_path, capsys):
    (tmp_path / "suite.yaml").write_text(LONG)
    first = subprocess.Popen(cli_command("run", "suite.yaml", "--out", "out"), cwd=tmp_path, env=cli_env(),
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        lock = tmp_path / "out" / ".lock.run.lock"
        end = time.monotonic() + 120
        while time.monotonic() < end and not (lock.is_file() and f"process {first.pid}" in lock.read_text()):
            assert first.poll() is None, "the first run ended before it held its lock"
            time.sleep(0.2)
        assert f"process {first.pid}" in lock.read_text()
        assert main(["run", str(tmp_path / "suite.yaml"), "--out", str(tmp_path / "out")]) == 2
        err = " ".join(capsys.readouterr().err.split())
        assert f"process {first.pid}" in err and "is running it now" in err and "another --out" in err
        assert first.poll() is None  # the first one is untouched
    finally:
        os.killpg(first.pid, signal.SIGKILL)
        first.wait(timeout=60)
