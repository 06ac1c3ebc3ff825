"""Checkpoints named by content too: a checkpoint records the SHA-256 of its weights and is checked against it
on every read; a damaged cached one is set aside and pretrained again; a cached one whose weights differ
from those finished runs recorded is never silently used by the runs still to train."""

from __future__ import annotations

import textwrap

import pytest
import torch

from offenc_bench.cli import main
from offenc_bench.pretrain.checkpoints import (
    DamagedCheckpointError,
    encoder_checkpoint,
    read_encoder_checkpoint,
    save_atomic,
    weights_digest,
)
from offenc_bench.results.document import find_results, load_result

SUITE = textwrap.dedent("""\
    suite: weights
    routes: {file: routes_training.xml, ids: ["31"]}
    env: {name: highway, options: {image_size: 32}}
    corpus: {dir: videos, hours: 0.005, image_size: 32, video_seconds: 6}
    encoders:
      - {name: vae, options: {width: 8}, pretrain: {data: videos, steps: 2, batch_size: 4, num_workers: 0}}
    heads: [avg1d_s]
    algorithm: {name: ppo, options: {num_steps_per_env: 8, tensorboard: false}}
    seeds: [0, 1]
    num_envs: 2
    budget: {env_steps: 32}
    evaluation: {max_steps: 10}
    """)


def _checkpoint(value: float) -> dict:
    return encoder_checkpoint(scheme="vae", encoder_options={"width": 8}, scheme_options={}, config={},
                              data_fingerprint="", step=1,
                              state_dict={"w": torch.full((2, 3), value), "n": torch.tensor(3)})


def test_a_checkpoint_records_its_weights_digest_and_a_changed_tensor_is_refused(tmp_path):
    path = tmp_path / "ckpt.pt"
    data = _checkpoint(1.0)
    assert data["weights_sha256"] == weights_digest(data["state_dict"])
    assert data["weights_sha256"] != _checkpoint(1.5)["weights_sha256"]  # it moves with any weight
    save_atomic(data, path)
    assert read_encoder_checkpoint(path)["weights_sha256"] == data["weights_sha256"]
    data["state_dict"]["w"][0, 0] = 2.0  # one value changed, the recorded digest kept: a damaged file
    save_atomic(data, path)
    with pytest.raises(DamagedCheckpointError, match=r"ckpt.pt: the weights do not match the SHA-256 .* delete it"):
        read_encoder_checkpoint(path)
    legacy = _checkpoint(1.0)
    del legacy["weights_sha256"]  # written before the digest existed: read as before
    save_atomic(legacy, path)
    assert "weights_sha256" not in read_encoder_checkpoint(path)


def test_cached_weights_that_differ_from_the_recorded_ones_are_refused_then_reported(tmp_path, capsys):
    (tmp_path / "suite.yaml").write_text(SUITE)
    out = tmp_path / "out"
    assert main(["run", str(tmp_path / "suite.yaml"), "--out", str(out)]) == 0
    results = [load_result(p) for p in find_results(out / "weights")]
    [cached] = out.glob("checkpoints/vae-*.pt")
    assert {r["provenance"]["encoder_checkpoint_sha256"] for r in results} != set()

    # the same recipe pretrained again to other weights (as on a fresh render of a corpus)
    data = read_encoder_checkpoint(cached)
    data["state_dict"] = {k: v + 0.01 if v.is_floating_point() else v for k, v in data["state_dict"].items()}
    data["weights_sha256"] = weights_digest(data["state_dict"])
    save_atomic(data, cached)
    capsys.readouterr()
    # every run finished: nothing trains on the new weights, and the rerun says so in one warning line
    assert main(["run", str(tmp_path / "suite.yaml"), "--out", str(out)]) == 0
    err = " ".join(capsys.readouterr().err.split())
    assert "warning:" in err and "finished runs were trained on other weights" in err
    assert "every run of it is finished" in err
    # one run to train again: it would sit on other weights than its finished sibling, so it is refused
    [seed1] = out.glob("weights/vae-avg1d_s-s1-*")
    for file in sorted(seed1.rglob("*"), reverse=True):
        file.rmdir() if file.is_dir() else file.unlink()
    seed1.rmdir()
    assert main(["run", str(tmp_path / "suite.yaml"), "--out", str(out)]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "finished runs were trained on other weights" in err and "vae-avg1d_s-s0-" in err
    assert "Put back the checkpoint those runs were trained on" in err
    assert not list(out.glob("weights/vae-avg1d_s-s1-*/result.json"))


def test_a_damaged_cached_checkpoint_is_set_aside_and_pretrained_again(tmp_path, capsys):
    (tmp_path / "suite.yaml").write_text(SUITE.replace("seeds: [0, 1]", "seeds: [0]"))
    out = tmp_path / "out"
    assert main(["run", str(tmp_path / "suite.yaml"), "--out", str(out)]) == 0
    [cached] = out.glob("checkpoints/vae-*.pt")
    data = read_encoder_checkpoint(cached)
    next(iter(data["state_dict"].values())).add_(1.0)  # bit rot: the recorded digest no longer fits
    save_atomic(data, cached)
    for run in out.glob("weights/*/"):  # its run to train again, so the checkpoint is needed
        for file in sorted(run.rglob("*"), reverse=True):
            file.rmdir() if file.is_dir() else file.unlink()
        run.rmdir()
    capsys.readouterr()
    assert main(["run", str(tmp_path / "suite.yaml"), "--out", str(out)]) == 0
    err = " ".join(capsys.readouterr().err.split())
    assert "the weights do not match the SHA-256" in err and "set aside as" in err
    assert cached.with_name(cached.name + ".damaged").is_file()
    fresh = read_encoder_checkpoint(cached)  # pretrained again: its weights fit the digest it records
    assert fresh["weights_sha256"] == weights_digest(fresh["state_dict"])
    assert len(list(out.glob("weights/*/result.json"))) == 1
