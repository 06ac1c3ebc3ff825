"""Faults a long board meets on one machine, each ending in one message with nothing lost: the disk filling
during a run, an env worker killed by the system, a damaged cache file (see also tests/test_probe.py,
tests/test_checkpoint_weights.py and tests/test_run_lock.py for the others)."""

from __future__ import annotations

import errno
import json
import os
import signal
from contextlib import contextmanager

import pytest
from driving_helpers import TINY_SUITE

from offenc_bench.cli import main
from offenc_bench.results.checked_json import DamagedCacheWarning, read_checked_json, write_checked_json

SUITE = (TINY_SUITE.replace("SUITE", "faults").replace("ENCODER", "{name: random, options: {width: 8}}")
         .replace("seeds: [0]", "seeds: [0, 1]")
         )


@pytest.fixture(autouse=True)
def save_every_iteration(monkeypatch):
    monkeypatch.setenv("OFFENC_BENCH_SAVE_EVERY_S", "0")  # a resume state after every PPO iteration
    monkeypatch.setenv("OFFENC_BENCH_PIPELINE", "sequential")  # no measuring which pipeline is faster


def error_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("error:")]


def test_a_full_disk_ends_in_one_message_keeps_finished_runs_and_the_rerun_resumes(tmp_path, monkeypatch, capsys):
    import offenc_bench.results.layout as layout

    suite = tmp_path / "suite.yaml"
    suite.write_text(SUITE)
    out = tmp_path / "out"
    real = layout.atomic_open

    @contextmanager
    def full_for_the_second_result(path, mode="w"):
        with real(path, mode) as handle:  # the disk fills while the second run's result is written
            if path.name == "result.json" and "-s1-" in path.parent.name:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            yield handle

    monkeypatch.setattr(layout, "atomic_open", full_for_the_second_result)
    assert main(["run", str(suite), "--out", str(out), "--threads", "1"]) == 1
    [line] = error_lines(capsys.readouterr().err)
    assert "the disk is full (No space left on device writing " in line and "result.json" in line
    assert "run the same command again" in line and "resumes from its last saved state" in line
    [first] = (out / "faults").glob("*-s0-*")
    [second] = (out / "faults").glob("*-s1-*")
    kept = (first / "result.json").read_bytes()
    assert json.loads(kept)["seed"] == 0
    assert not (second / "result.json").exists() and (second / "resume" / "state.pt").is_file()
    assert not list(second.rglob(".*.tmp"))  # no partial file left behind
    monkeypatch.setattr(layout, "atomic_open", real)
    assert main(["run", str(suite), "--out", str(out), "--threads", "1"]) == 0
    assert (first / "result.json").read_bytes() == kept
    resumed = json.loads((second / "result.json").read_text())
    assert resumed["provenance"]["resumed_from"]["iteration"] > 0


def test_an_env_worker_killed_by_the_system_names_the_run_and_the_env_and_the_rerun_resumes(
        tmp_path, monkeypatch, capsys):
    from offenc_bench.rl.env_worker import EnvWorker

    suite = tmp_path / "suite.yaml"
    suite.write_text(SUITE.replace("seeds: [0, 1]", "seeds: [0]") + "resources: {env_workers: 1}\n")
    out = tmp_path / "out"
    real, calls = EnvWorker.send_step, []

    def killed_at_the_tenth_step(self, actions):
        calls.append(1)
        if len(calls) == 10:
            os.kill(self.process.pid, signal.SIGKILL)
            self.process.join(5)
        return real(self, actions)

    monkeypatch.setattr(EnvWorker, "send_step", killed_at_the_tenth_step)
    assert main(["run", str(suite), "--out", str(out), "--threads", "1"]) == 1
    [line] = error_lines(capsys.readouterr().err)
    assert "[1/1] faults-" in line or "random-avg1d_s-s0" in line
    assert "(env 'highway')" in line and "was killed by SIGKILL" in line and "out-of-memory killer" in line
    assert "this run resumes from its last saved state" in line
    [run] = (out / "faults").glob("*-s0-*")
    assert (run / "resume" / "state.pt").is_file() and not (run / "result.json").exists()
    monkeypatch.setattr(EnvWorker, "send_step", real)
    assert main(["run", str(suite), "--out", str(out), "--threads", "1"]) == 0
    assert json.loads((run / "result.json").read_text())["provenance"]["resumed_from"]["iteration"] > 0


def test_a_checked_cache_file_reads_back_and_a_damaged_one_is_set_aside(tmp_path):
    file = tmp_path / "probe.json"
    assert read_checked_json(file, "the cached probe") is None  # none yet
    write_checked_json(file, {"r2": {"fmap": {"lateral_offset": 0.25}}})
    assert read_checked_json(file, "the cached probe") == {"r2": {"fmap": {"lateral_offset": 0.25}}}
    data = json.loads(file.read_text())
    data["content"]["r2"]["fmap"]["lateral_offset"] = 0.5
    file.write_text(json.dumps(data))
    with pytest.warns(DamagedCacheWarning, match=r"the cached probe .*probe.json is damaged \(its content does "
                                                 r"not match its digest\): set aside as probe.json.damaged"):
        assert read_checked_json(file, "the cached probe") is None
    assert not file.exists() and (tmp_path / "probe.json.damaged").is_file()
    file.write_bytes(b'{"content_sha256": "ab", "cont')
    with pytest.warns(DamagedCacheWarning, match="is damaged"):
        assert read_checked_json(file, "the cached probe") is None
    file.write_text(json.dumps({"r2": {}}))  # a plain file from before cache files carried a digest
    assert read_checked_json(file, "the cached probe") == {"r2": {}}
