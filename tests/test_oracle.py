"""The ``oracle`` control: the backbone trained on the driving state, planned and run as a control."""

from __future__ import annotations

import pytest
import torch
from offenc_bench_plugins.encoders import oracle

from offenc_bench.plugins import get_registry
from offenc_bench.pretrain.loop import pretrain
from offenc_bench.run.pretraining import plan_suite_pretraining, resolve_checkpoints
from offenc_bench.suite.load import load_suite
from offenc_bench.suite.corpus import ensure_corpus


def labelled_batches(size: int = 16, batch: int = 8, seed: int = 0):
    """Endless toy batches whose image brightness on the left half carries the lateral offset and on
    the right half the heading error (the other two targets are zero): learnable from pixels."""
    g = torch.Generator().manual_seed(seed)
    while True:
        lateral = torch.rand(batch, generator=g) * 3.5 - 1.75
        heading = torch.rand(batch, generator=g) * 0.2 - 0.1
        clips = torch.zeros(batch, 3, 4, size, size)
        clips[..., : size // 2] = (0.5 + lateral / 3.5).view(-1, 1, 1, 1, 1)
        clips[..., size // 2:] = (0.5 + heading / 0.2).view(-1, 1, 1, 1, 1)
        yield {"clips": clips, "lateral_offset": lateral, "heading_error": heading,
               "curvature_ahead": torch.zeros(batch), "gap_ahead": torch.full((batch,), 100.0)}


def test_the_objective_scales_the_state_like_the_state_control():
    objective = oracle.OracleObjective(oracle.build(width=4), {})
    batch = next(labelled_batches())
    y = objective.targets(batch)
    assert y.shape == (8, 4)
    assert torch.allclose(y[:, 0], batch["lateral_offset"] / 1.75)
    assert torch.allclose(y[:, 1], batch["heading_error"] / 0.1)
    assert torch.all(y[:, 3] == 1.0)  # a gap beyond the cap reads as the cap: nobody ahead
    with pytest.raises(ValueError, match="the batch lacks \\['curvature_ahead'\\] .* delete it so `run` renders"):
        objective.targets({k: v for k, v in batch.items() if k != "curvature_ahead"})
    with pytest.raises(ValueError, match="unknown"):
        oracle.OracleObjective(oracle.build(width=4), {"beta": 1.0})


def test_prepare_sizes_the_readout_by_the_clips_fmap():
    objective = oracle.OracleObjective(oracle.build(width=4), {})
    objective.prepare(48, 4)
    assert objective.readout.in_features == 32 * 3 * 3  # fmap (8 w, 1, 3, 3) at 48 px, time-averaged
    assert "proj" not in oracle.build(width=4)(torch.zeros(1, 3, 4, 48, 48))  # the read-out is not a projection


def test_pretraining_the_oracle_learns_the_targets(tmp_path):
    import csv

    spec = get_registry().get("encoder", "oracle")
    loop = {"steps": 80, "batch_size": 8, "lr": 3e-3, "image_size": 16, "seed": 0, "num_workers": 0}
    path = pretrain(spec, {"width": 4}, {}, loop, labelled_batches(), tmp_path / "oracle.pt", progress=False)
    with (tmp_path / "oracle.losses.csv").open() as handle:
        losses = [float(row["loss"]) for row in csv.DictReader(handle)]
    assert len(losses) == 80 and sum(losses[-10:]) < 0.3 * sum(losses[:10])  # it reads the state off the pixels
    encoder = spec.build(checkpoint=path).eval()
    assert "proj" not in encoder(next(labelled_batches())["clips"])  # frozen for RL: fmap only


SUITE = """\
suite: oracle-test
routes: {{file: routes_training.xml, ids: ["31"]}}
env: {{name: highway, options: {{image_size: 32}}}}
corpus: {{dir: own, hours: 0.004, image_size: 32, video_seconds: 5, in_domain: true}}
encoders:
  - {{name: random, options: {{width: 8}}}}
heads: [avg1d_s]
controls:
  - {{encoder: state, head: fc_s}}
  - {{encoder: {{name: oracle, options: {{width: 8}}, pretrain: {{data: own, steps: 2, batch_size: 4, num_workers: 0}}}},
     head: avg1d_s}}
seeds: [0]
num_envs: 2
budget: {{env_steps: 128}}
"""


def test_a_control_that_pretrains_gets_its_checkpoint_and_stays_a_control(tmp_path):
    path = tmp_path / "suite.yaml"
    path.write_text(SUITE.format())
    suite = load_suite(path, registry=get_registry())
    ensure_corpus(suite, progress=False)
    plans = plan_suite_pretraining(suite, get_registry())
    assert list(plans) == [2]  # encoder entries: random (0), then the controls: state (1), oracle (2)
    runs, jobs = resolve_checkpoints(suite, get_registry(), tmp_path / "runs", plans=plans)
    oracle_runs = [r for r in runs if r.encoder.name == "oracle"]
    assert len(oracle_runs) == 1 and oracle_runs[0].control and oracle_runs[0].checkpoint_id.startswith("oracle-")
    assert [runs[i].encoder.name for i in jobs[0].runs] == ["oracle"]
    assert all(r.checkpoint is None for r in runs if r.encoder.name != "oracle")


def test_snapshots_and_the_probe_curve_of_a_pretraining(tmp_path):
    """snapshot_every keeps step 0 and every N steps beside the checkpoint (the identity unchanged); the
    probe curve probes each on a corpus and says whether it flattened."""
    from offenc_bench.cli import main
    from offenc_bench.data.corpus import make_videos
    from offenc_bench.pretrain.checkpoints import read_encoder_checkpoint
    from offenc_bench.pretrain.loop import snapshots
    from offenc_bench.run.probe.curve import flattened

    make_videos(tmp_path / "c", 0.01, image_size=32, env="highway", video_seconds=5, progress=False)
    common = ["pretrain", "--scheme", "vae", "--data", str(tmp_path / "c"), "--set", "steps=4", "--set",
              "batch_size=4", "--set", "num_workers=0", "--set", "image_size=32", "--set", "width=4"]
    assert main([*common, "--out", str(tmp_path / "vae.pt"), "--set", "snapshot_every=2"]) == 0
    assert main([*common, "--out", str(tmp_path / "plain.pt")]) == 0
    assert [s for s, _ in snapshots(tmp_path / "vae.pt")] == [0, 2] and not snapshots(tmp_path / "plain.pt")
    with_snapshots, plain = (read_encoder_checkpoint(tmp_path / f) for f in ("vae.pt", "plain.pt"))
    assert with_snapshots["config"] == plain["config"]  # keeping snapshots is not part of the recipe
    assert main(["probe-curve", str(tmp_path / "vae.pt"), "--data", str(tmp_path / "c"), "--clips", "32"]) == 0
    rows = (tmp_path / "vae.probe-curve.csv").read_text().splitlines()
    assert rows[0].startswith("step,") and [r.split(",")[0] for r in rows[1:]] == ["0", "2", "4"]
    assert (tmp_path / "vae.probe-curve.png").stat().st_size > 0
    rising = [{"step": s, "fmap": v} for s, v in ((0, 0.0), (100, 0.1), (200, 0.3), (400, 0.5))]
    assert flattened(rising, "fmap") is False
    assert flattened([{**r, "fmap": min(r["fmap"], 0.3)} for r in rising], "fmap") is True
