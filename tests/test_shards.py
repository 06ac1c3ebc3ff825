"""``run``'s options for spreading a suite: ``--shard I/N`` slices it deterministically (``report`` merges
the shards and refuses gaps and overlaps, naming them), ``--device`` picks where it runs."""

from __future__ import annotations

import json
import shutil
import textwrap

import pytest

from offenc_bench.cli import main
from offenc_bench.report.build import build_report
from offenc_bench.report.load import ReportError
from offenc_bench.results.shards import parse_shard, shard_slice

SUITE = textwrap.dedent("""\
    suite: sharded
    routes: {file: routes_training.xml, ids: ["31"]}
    env: {name: highway, options: {image_size: 32}}
    episode: {max_steps: 20}
    encoders: [{name: random, options: {width: 8}}]
    heads: [avg1d_s]
    controls: [{encoder: state, head: fc_s}]
    algorithm: {name: ppo, options: {num_steps_per_env: 8, tensorboard: false}}
    seeds: [0, 1]
    num_envs: 2
    budget: {episodes: 1}
    evaluation: {max_steps: 10}
    """)


def test_parse_shard_and_round_robin_slices_cover_every_item_once():
    assert parse_shard("2/4") == (2, 4) and parse_shard(" 1 / 1 ") == (1, 1)
    for bad in ("0/4", "5/4", "2", "a/b", "1/0"):
        with pytest.raises(ValueError, match="--shard"):
            parse_shard(bad)
    items = list(range(10))
    slices = [shard_slice(items, i, 3) for i in (1, 2, 3)]
    assert slices == [[0, 3, 6, 9], [1, 4, 7], [2, 5, 8]]
    assert sorted(x for s in slices for x in s) == items


def test_shards_run_their_slices_and_the_report_merges_them_or_names_the_gap(tmp_path, capsys):
    suite = tmp_path / "suite.yaml"
    suite.write_text(SUITE)
    for i in (1, 2):
        assert main(["run", str(suite), "--out", str(tmp_path / f"s{i}"), "--shard", f"{i}/2"]) == 0
    shards = [json.loads((tmp_path / f"s{i}" / "sharded" / f"shard-{i}-of-2.json").read_text()) for i in (1, 2)]
    assert [len(s["runs"]) for s in shards] == [2, 2] and shards[0]["suite_runs"] == 4
    assert not set(shards[0]["runs"]) & set(shards[1]["runs"])
    assert not (tmp_path / "s1" / "sharded" / "runs.txt").exists()  # a shard never claims the whole suite

    report = build_report([tmp_path / "s1", tmp_path / "s2"], tmp_path / "report")
    assert not report.issues and sorted(len(e.runs) for e in report.entries) == [2, 2]

    with pytest.raises(ReportError, match=r"shard\(s\) 2/2 missing"):
        build_report([tmp_path / "s1"], tmp_path / "r1")
    shutil.copytree(tmp_path / "s1", tmp_path / "again")
    with pytest.raises(ReportError, match="shard 1/2 appears twice"):
        build_report([tmp_path / "s1", tmp_path / "s2", tmp_path / "again"], tmp_path / "r2")
    # a listed run without its result: that shard did not finish
    shutil.rmtree(tmp_path / "s2" / "sharded" / shards[1]["runs"][0])
    with pytest.raises(ReportError, match="has no result.json: that shard did not finish"):
        build_report([tmp_path / "s1", tmp_path / "s2"], tmp_path / "r3")

    assert main(["run", str(suite), "--out", str(tmp_path / "bad"), "--shard", "3/2"]) == 2
    assert "I must be between 1 and N" in capsys.readouterr().err


def test_run_refuses_a_device_torch_cannot_name(tmp_path, capsys):
    suite = tmp_path / "suite.yaml"
    suite.write_text(SUITE)
    assert main(["run", str(suite), "--out", str(tmp_path / "out"), "--device", "gpu!"]) == 2
    assert "--device gpu!" in capsys.readouterr().err and not (tmp_path / "out").exists()


COOPERATING = textwrap.dedent("""\
    suite: together
    routes: {file: routes_training.xml, ids: ["31"]}
    env: {name: highway, options: {image_size: 32}}
    episode: {max_steps: 20}
    corpus: {dir: videos, hours: 0.005, image_size: 32, video_seconds: 6}
    encoders:
      - {name: random, options: {width: 8}}
      - {name: vae, options: {width: 8}, pretrain: {data: videos, steps: 30, batch_size: 4, num_workers: 0}}
    heads: [avg1d_s]
    probe: {data: videos, clips: 16, supervised_steps: 5}
    algorithm: {name: ppo, options: {num_steps_per_env: 8, tensorboard: false}}
    seeds: [0, 1]
    num_envs: 2
    budget: {episodes: 1}
    evaluation: {max_steps: 10}
    """)


def test_two_shards_started_together_share_the_corpus_and_the_checkpoint_and_give_one_process_results(tmp_path):
    import subprocess

    from tests.cli_process import cli_command, cli_env
    from tests.result_compare import same_results

    (tmp_path / "suite.yaml").write_text(COOPERATING)
    shards = [subprocess.Popen(cli_command("run", "suite.yaml", "--out", "out", "--shard", f"{i}/2"),
                               cwd=tmp_path, env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True) for i in (1, 2)]
    logs = [shard.communicate(timeout=600)[0] for shard in shards]
    assert [shard.returncode for shard in shards] == [0, 0], logs
    both = "\n".join(logs)
    assert both.count("rendering the suite's corpus") == 1 and "interrupted" not in both, both
    # one shard trained the checkpoint; the other waited for it (or found it cached) and trained nothing
    assert both.count("cached, skipped") + both.count("trained by that process") == 1, both
    losses = next((tmp_path / "out" / "checkpoints").glob("vae-*.losses.csv")).read_text().splitlines()
    assert len(losses) == 1 + 30  # a header and each of the 30 steps once
    assert len(list((tmp_path / "out" / "probes").glob("references-*.json"))) == 1

    assert main(["report", str(tmp_path / "out" / "together"), "--out", str(tmp_path / "report")]) == 0
    # the one-process run in a process like the shards' (pretraining's float rounding follows the threads)
    one = subprocess.run(cli_command("run", "suite.yaml", "--out", "one"), cwd=tmp_path, env=cli_env(),
                         capture_output=True, text=True, timeout=600)
    assert one.returncode == 0, one.stderr
    assert same_results(tmp_path / "one", tmp_path / "out") == []
