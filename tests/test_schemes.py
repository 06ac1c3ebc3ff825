"""The moco, byol and vae pretraining schemes: losses, learning on tiny data, and their checkpoints.

Tiny configurations throughout (width 8, 32 px, batch 4-8) on the moving-blob videos of
``synthetic_video``, whose pair positives share only the video's identity.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from offenc_bench_plugins.encoders import byol, moco, vae
from synthetic_video import blob_batch, blob_batches

from offenc_bench.plugins import get_registry
from offenc_bench.pretrain.checkpoints import CheckpointError, read_encoder_checkpoint
from offenc_bench.pretrain.config import OptionError, resolve_scheme_options
from offenc_bench.pretrain.loop import pretrain

SCHEMES = ("moco", "byol", "vae")
TINY = {"width": 8}


def spec_of(name: str):
    return get_registry().get("encoder", name)


def train(name: str, out, steps: int, batch_size: int = 8, scheme: dict | None = None, **loop):
    """Pretrain ``name`` on blobs; returns (checkpoint path, trained encoder module, losses, logged columns)."""
    spec = spec_of(name)
    kept = []

    def build(**options):
        kept.append(spec.build(**options))
        return kept[-1]

    # Same name and scheme, but the factory keeps the module it made, so the test can compare the
    # trained encoder itself with what the checkpoint gives back.
    capturing = dataclasses.replace(spec, build=build)
    config = {"steps": steps, "batch_size": batch_size, "checkpoint_every": 10**6, "device": "cpu", **loop}
    sampling = spec.pretrain.sampling
    path = pretrain(capturing, TINY, scheme or {}, config,
                    lambda start: blob_batches(sampling, batch_size, 32, 0, start), out, progress=False)
    import csv

    rows = list(csv.DictReader((out.parent / f"{out.stem}.losses.csv").open()))
    columns = {k: np.array([float(r[k]) if r[k] else math.nan for r in rows]) for k in rows[0]}
    return path, kept[0], columns["loss"], columns


def head_tail(values: np.ndarray, k: int = 20) -> tuple[float, float]:
    return float(values[:k].mean()), float(values[-k:].mean())


# ------------------------------------------------------------------------------------------ losses
def test_info_nce_matches_a_hand_computed_value():
    q = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    k = torch.tensor([[0.6, 0.8], [0.0, 1.0]])
    queue = torch.tensor([[1.0, 0.0]])
    loss, logits = moco.info_nce(q, k, queue, temperature=0.1)
    # row 0: q0.k0 = 0.6 (positive), q0.k1 = 0, q0.n = 1; row 1: q1.k0 = 0.8, q1.k1 = 1 (positive), q1.n = 0
    row0 = -math.log(math.exp(6) / (math.exp(6) + math.exp(0) + math.exp(10)))
    row1 = -math.log(math.exp(10) / (math.exp(8) + math.exp(10) + math.exp(0)))
    assert loss.item() == pytest.approx((row0 + row1) / 2, rel=1e-6)
    assert torch.allclose(logits, torch.tensor([[6.0, 0.0, 10.0], [8.0, 10.0, 0.0]]))
    # without a queue only the batch's keys compete
    alone, _ = moco.info_nce(q, k, None, temperature=0.1)
    expected = (-math.log(math.exp(6) / (math.exp(6) + 1)) - math.log(math.exp(10) / (math.exp(8) + math.exp(10)))) / 2
    assert alone.item() == pytest.approx(expected, rel=1e-6)


def test_info_nce_leaves_keys_of_the_querys_own_video_out():
    # Three samples of videos 5, 7 and 5 again; queued keys of videos 5, 9 and 7. Rows 0 and 1 have a queued
    # key of their own video at logit 10, row 0 and 2 an in-batch one: as negatives they would dominate.
    q = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]])
    k = torch.tensor([[0.6, 0.8], [0.0, 1.0], [1.0, 0.0]])
    queue = torch.tensor([[1.0, 0.0], [0.8, 0.6], [0.0, 1.0]])
    videos, queue_videos = torch.tensor([5, 7, 5]), torch.tensor([5, 9, 7])
    loss, logits = moco.info_nce(q, k, queue, 0.1, videos, queue_videos)

    def row(positive: float, negatives: list[float]) -> float:
        return -math.log(math.exp(positive) / (math.exp(positive) + sum(math.exp(n) for n in negatives)))

    # row 0 (video 5): positive 6; k1 0 (video 7), queued 8 (video 9) and 0 (video 7) count;
    #   k2 (video 5: 10) and queued n0 (video 5: 10) are left out
    # row 1 (video 7): positive 10; k0 8, k2 0 (video 5), queued 0 (video 5) and 6 (video 9) count;
    #   queued n2 (video 7: 10) is left out
    # row 2 (video 5): positive 6; k1 8 (video 7), queued 9.6 (video 9) and 8 (video 7) count;
    #   k0 (video 5: 10) and queued n0 (video 5: 6) are left out
    expected = (row(6, [0, 8, 0]) + row(10, [8, 0, 0, 6]) + row(6, [8, 9.6, 8])) / 3
    assert loss.item() == pytest.approx(expected, rel=1e-6)
    masked = torch.tensor([[0, 0, 1, 1, 0, 0], [0, 0, 0, 0, 0, 1], [1, 0, 0, 1, 0, 0]], dtype=torch.bool)
    assert torch.isneginf(logits[masked]).all() and torch.isfinite(logits[~masked]).all()
    # Without videos (or with unknown ones) every other key is a negative, as before.
    plain, _ = moco.info_nce(q, k, queue, 0.1)
    assert plain.item() == pytest.approx((row(6, [0, 10, 10, 8, 0]) + row(10, [8, 0, 0, 6, 10])
                                          + row(6, [10, 8, 6, 9.6, 8])) / 3, rel=1e-6)
    unknown, _ = moco.info_nce(q, k, queue, 0.1, torch.full((3,), -1), torch.full((3,), -1))
    assert unknown.item() == pytest.approx(plain.item(), rel=1e-6)
    # Backward through the -inf logits makes no NaN.
    q.requires_grad_(True)
    moco.info_nce(q, k, queue, 0.1, videos, queue_videos)[0].backward()
    assert torch.isfinite(q.grad).all()


@pytest.mark.parametrize("symmetric", [False, True])
def test_moco_pairs_each_query_with_the_key_of_its_other_clip(symmetric):
    """Temporal persistency: the positive of q(clips_i) is k(positives_i), a different clip of the video.
    A by-hand InfoNCE (no queue, no videos) is the oracle; pairing a query with its own clip's key would
    make each positive logit exactly 1 / temperature and the loss something else."""
    torch.manual_seed(0)
    encoder = spec_of("moco").build(width=8)
    objective = moco.MoCoObjective(encoder, {"queue_size": 0, "symmetric": symmetric})
    clips, positives = torch.rand(4, 3, 4, 16, 16), torch.rand(4, 3, 4, 16, 16)
    loss, _ = objective({"clips": clips, "positives": positives})
    with torch.no_grad():
        def nce(query_clips, key_clips):
            q = F.normalize(encoder(query_clips)["proj"], dim=1)
            k = F.normalize(objective.key_encoder(key_clips)["proj"], dim=1)
            return F.cross_entropy(q @ k.T / 0.1, torch.arange(4))
        expected = nce(clips, positives)
        if symmetric:
            expected = 0.5 * (expected + nce(positives, clips))
        own = nce(clips, clips)
    assert abs(expected.item() - own.item()) > 1e-3  # the two pairings tell apart here
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)


def test_moco_queue_keeps_each_keys_video_and_masks_it():
    objective = moco.build_objective(moco.build(**TINY), {"queue_size": 6})
    batch = blob_batch(0, "pair", batch_size=4)
    distinct, _ = objective({**batch, "video": torch.tensor([0, 1, 2, 3])})
    paired, _ = objective({**batch, "video": torch.tensor([0, 0, 1, 1])})
    assert paired.item() < distinct.item()  # each query lost its in-batch negative of its own video
    objective.after_step(1)
    assert objective.queued_videos().tolist() == [0, 0, 1, 1]
    # The queued keys of video 0 are left out for a query of video 0, the others still count.
    later = {**blob_batch(1, "pair", batch_size=4), "video": torch.tensor([0, 4, 5, 6])}
    loss, _ = objective(later)
    with torch.no_grad():
        views = torch.cat([later["clips"], later["positives"]])
        queries = F.normalize(objective.encoder(views)["proj"], dim=1)
        keys = F.normalize(objective.key_encoder(views.roll(4, dims=0))["proj"], dim=1)
    halves = [moco.info_nce(queries[s], keys[s], objective.queued(), 0.1, later["video"],
                            torch.tensor([0, 0, 1, 1]))[0] for s in (slice(0, 4), slice(4, 8))]
    assert loss.item() == pytest.approx(0.5 * (halves[0] + halves[1]).item(), rel=1e-5)
    every, _ = moco.info_nce(queries[:4], keys[:4], objective.queued(), 0.1)
    assert halves[0].item() != pytest.approx(every.item(), rel=1e-4)
    # The videos are a buffer: a resumed objective has them.
    fresh = moco.build_objective(moco.build(**TINY), {"queue_size": 6})
    fresh.load_state_dict(objective.state_dict())
    assert fresh.queued_videos().tolist() == [0, 0, 1, 1]
    # `same_video_negatives: true` is the objective without the mask: as if every sample were its own video.
    unmasked = moco.build_objective(moco.build(**TINY), {"queue_size": 6, "same_video_negatives": True})
    unmasked.load_state_dict(fresh.state_dict())
    masked = {**batch, "video": torch.tensor([0, 0, 1, 1])}
    own = {**batch, "video": torch.tensor([7, 8, 9, 10])}  # none in the queue either
    assert unmasked(masked)[0].item() == pytest.approx(fresh(own)[0].item(), rel=1e-6)
    with pytest.raises(ValueError, match=r"batch\['video'\] int64 video ids \(4,\)"):
        objective({**batch, "video": torch.zeros(4, 1, dtype=torch.long)})


def test_byol_loss_is_two_minus_two_cosine():
    p, t = torch.tensor([[3.0, 0.0], [1.0, 1.0]]), torch.tensor([[1.0, 0.0], [-2.0, 0.0]])
    assert torch.allclose(byol.normalized_mse(p, t), torch.tensor([0.0, 2 - 2 * (-1 / math.sqrt(2))]))


def test_vae_kl_of_the_prior_is_zero_and_grows_with_mu():
    zero = torch.zeros(2, 3, 1, 2, 2)
    assert torch.allclose(vae.kl_divergence(zero, zero), torch.zeros(2))
    assert vae.kl_divergence(torch.ones(1, 1, 1, 1, 1), torch.zeros(1, 1, 1, 1, 1)).item() == pytest.approx(0.5)


def test_vae_loss_of_the_papers_setting_is_the_summed_elbo_per_clip():
    clips = torch.full((2, 3, 4, 2, 2), 0.5)  # N = 48 values per clip
    recon = clips + torch.tensor([0.1, 0.2]).view(2, 1, 1, 1, 1)  # squared errors 0.01 and 0.04 per value
    mu = torch.tensor([[0.5, 1.0], [0.0, 0.0]]).view(2, 2, 1, 1, 1)
    logvar = torch.tensor([[0.0, 0.0], [math.log(2.0), 0.0]]).view(2, 2, 1, 1, 1)
    # KL per clip: 0.5 * sum(mu^2 + var - 1 - logvar) = 0.5 * (0.25 + 1) = 0.625 and 0.5 * (1 - log 2)
    kl = (0.625 + 0.5 * (1 - math.log(2.0))) / 2
    sse = (48 * 0.01 + 48 * 0.04) / 2  # summed over each clip's 48 values, mean over the batch
    loss, mse, logged_kl = vae.vae_loss(recon, clips, mu, logvar, beta=1.0, reduction="clip")
    assert loss.item() == pytest.approx(sse + kl, rel=1e-5)
    assert mse.item() == pytest.approx(0.025, rel=1e-5) and logged_kl.item() == pytest.approx(kl, rel=1e-5)
    # Per value, the default: the same terms divided by N, the KL weighted by beta = 0.02.
    value, _, _ = vae.vae_loss(recon, clips, mu, logvar, beta=0.02)
    assert value.item() == pytest.approx(0.025 + 0.02 * kl / 48, rel=1e-5)
    per_value, _, _ = vae.vae_loss(recon, clips, mu, logvar, 1.0, "value")  # the paper's, divided by N
    assert per_value.item() == pytest.approx((sse + kl) / 48, rel=1e-5)


def test_vae_objective_with_the_papers_options_computes_that_loss():
    assert vae.SCHEME_DEFAULTS["beta"] == 0.02 and vae.SCHEME_DEFAULTS["reduction"] == "value"
    objective = vae.build_objective(vae.build(**TINY), {"beta": 1.0, "reduction": "clip"}).eval()
    clips = blob_batch(0, "clip", batch_size=2)["clips"]
    torch.manual_seed(3)
    loss, logged = objective({"clips": clips})
    torch.manual_seed(3)
    with torch.no_grad():
        mu, logvar = objective.encode(clips)
        recon = objective.decoder(mu + torch.randn_like(mu) * (0.5 * logvar).exp(), tuple(clips.shape[2:]))
    sse = (recon - clips).pow(2).sum(dim=(1, 2, 3, 4)).mean()
    kl = (0.5 * (mu.pow(2) + logvar.exp() - 1 - logvar)).sum(dim=(1, 2, 3, 4)).mean()
    assert loss.item() == pytest.approx((sse + kl).item(), rel=1e-4)
    assert logged["mse"] == pytest.approx(sse.item() / clips[0].numel(), rel=1e-4)


def test_moco_queue_is_a_fifo_that_fills_then_wraps():
    objective = moco.build_objective(moco.build(**TINY), {"queue_size": 5})
    batch = blob_batch(0, "pair", batch_size=4)
    pushed = []
    for step in (1, 2):
        objective({**batch, "video": torch.arange(4) + 10 * step})
        pushed.append(objective._pending[0].clone())
        objective.after_step(step)
    assert int(objective.queue_len) == 5 and int(objective.queue_ptr) == 3
    # slots 0-3 held step 1's keys; step 2's four keys went to slots 4, 0, 1, 2; their videos with them
    assert torch.equal(objective.queue[4], pushed[1][0]) and torch.equal(objective.queue[:3], pushed[1][1:])
    assert torch.equal(objective.queue[3], pushed[0][3])
    assert objective.queue_video.tolist() == [21, 22, 23, 13, 20]


def test_key_encoder_moves_towards_the_encoder_by_the_momentum():
    objective = moco.build_objective(moco.build(**TINY), {"momentum": 0.9})
    online = next(objective.encoder.parameters())
    key = next(objective.key_encoder.parameters())
    before = key.detach().clone()
    with torch.no_grad():
        online.add_(1.0)
    objective.after_step(1)
    assert torch.allclose(key, 0.9 * before + 0.1 * online.detach(), atol=1e-6)
    assert not key.requires_grad


def test_vae_proj_is_the_spatial_mean_of_mu():
    encoder = vae.build(**TINY).eval()
    objective = vae.build_objective(encoder, {})
    clips = blob_batch(0, "clip", batch_size=3)["clips"]
    with torch.no_grad():
        mu, logvar = objective.encode(clips)
        taps = encoder(clips)
        recon = objective.decoder(mu, tuple(clips.shape[2:]))
    assert mu.shape == logvar.shape == (3, 128, 1, 2, 2)
    assert torch.allclose(taps["proj"], mu.mean(dim=(2, 3, 4)), atol=1e-5)
    assert recon.shape == clips.shape and 0 <= recon.min() and recon.max() <= 1
    # a size the backbone does not divide is matched too
    odd = torch.rand(1, 3, 4, 40, 40)
    with torch.no_grad():
        assert objective.decoder(objective.encode(odd)[0], (4, 40, 40)).shape == odd.shape


@pytest.mark.parametrize(("name", "bad", "message"), [
    ("moco", {"temperature": 0}, "'temperature' must be a positive number"),
    ("moco", {"queue_size": -1}, "'queue_size' must be an integer >= 0"),
    ("byol", {"momentum": 1.5}, "'momentum' must be a number in [0, 1]"),
    ("vae", {"beta": -1}, "'beta' must be a number >= 0"),
    ("vae", {"reduction": "sum"}, "'reduction' must be one of 'value', 'clip', got 'sum'"),
    ("moco", {"same_video_negatives": 0}, "'same_video_negatives' must be true or false"),
])
def test_objectives_reject_bad_option_values(name, bad, message):
    spec = spec_of(name)
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        spec.pretrain.build_objective(spec.build(**TINY), {**spec.pretrain.defaults, **bad})


def test_scheme_options_unknown_or_of_the_wrong_type_name_the_option():
    with pytest.raises(OptionError, match="unknown moco option 'temprature'; did you mean 'temperature'"):
        resolve_scheme_options(spec_of("moco"), {"temprature": 0.2})
    with pytest.raises(OptionError, match="'symmetric' must be like its default True"):
        resolve_scheme_options(spec_of("byol"), {"symmetric": "yes"})


def test_registered_schemes_say_how_they_sample():
    found = {n: spec_of(n).pretrain for n in SCHEMES}
    assert {n: (s.sampling, s.hflip) for n, s in found.items()} == {
        "moco": ("pair", False), "byol": ("pair", False), "vae": ("clip", True)}
    assert found["moco"].defaults["temperature"] == 0.1
    assert moco.build(**TINY).options["norm"] == "group" and byol.build(**TINY).options["norm"] == "batch"


# ---------------------------------------------------------------------------------------- learning
def test_moco_loss_falls_well_below_chance(tmp_path):
    _, _, losses, logged = train("moco", tmp_path / "moco.pt", steps=150, scheme={"queue_size": 64}, lr=5e-4)
    chance = math.log(8 + 64)  # a uniform softmax over the batch's keys and a full queue
    first, last = head_tail(losses)
    assert last < 0.75 * chance and last < first - 0.5, (first, last)
    assert head_tail(logged["top1"])[1] > 0.2  # chance: 1/72
    assert logged["queue_fill"][-1] == 1.0


def test_byol_loss_falls_and_features_do_not_collapse(tmp_path):
    _, encoder, losses, logged = train("byol", tmp_path / "byol.pt", steps=150)
    first, last = head_tail(losses)
    assert last < 0.5 * first, (first, last)
    held_out = blob_batch(10**6, "clip", batch_size=64, seed=7)["clips"]
    with torch.no_grad():
        trained = F.normalize(encoder.eval()(held_out)["proj"], dim=1).std(dim=0).mean().item()
        initial = F.normalize(byol.build(**TINY).eval()(held_out)["proj"], dim=1).std(dim=0).mean().item()
    # 1/sqrt(128) = 0.088 for features spread over the sphere, 0 for a collapse to one point
    assert trained > 0.03 and trained > 2 * initial, (trained, initial)
    assert np.nanmin(logged["proj_std"][-20:]) > 0.02


def test_vae_reconstruction_error_falls(tmp_path):
    _, _, losses, logged = train("vae", tmp_path / "vae.pt", steps=120)
    first, last = head_tail(logged["mse"])
    assert last < 0.7 * first, (first, last)
    assert head_tail(losses)[1] < 0.7 * head_tail(losses)[0]
    assert np.all(logged["kl"] > 0)


# ------------------------------------------------------------------------------------- checkpoints
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A 3-step checkpoint of each scheme and the encoder module that training produced."""
    root = tmp_path_factory.mktemp("schemes")
    out = {}
    for name in SCHEMES:
        path, encoder, _, _ = train(name, root / f"{name}.pt", steps=3, batch_size=4)
        out[name] = (path, encoder)
    return out


@pytest.mark.parametrize("name", SCHEMES)
def test_checkpoint_round_trips_to_identical_outputs(trained, name):
    path, encoder = trained[name]
    loaded = spec_of(name).build(checkpoint=path)  # no options: the checkpoint's are used
    assert loaded.options == encoder.options and loaded.options["width"] == 8
    clips = blob_batch(99, "clip", batch_size=3)["clips"]
    with torch.no_grad():
        expected, got = encoder.eval()(clips), loaded.eval()(clips)
        fresh = spec_of(name).build(**TINY).eval()(clips)
    assert torch.equal(expected["fmap"], got["fmap"]) and torch.equal(expected["proj"], got["proj"])
    assert not torch.allclose(fresh["proj"], got["proj"])  # training changed the weights


@pytest.mark.parametrize("name", SCHEMES)
def test_checkpoint_holds_the_documented_fields(trained, name):
    data = read_encoder_checkpoint(trained[name][0])
    assert data["format"] == "offenc-bench-encoder" and data["version"] == 1 and data["scheme"] == name
    assert data["step"] == 3 and data["encoder_options"]["width"] == 8
    assert data["scheme_options"] == dict(spec_of(name).pretrain.defaults)
    assert data["config"]["steps"] == 3 and data["config"]["sampling"] == spec_of(name).pretrain.sampling
    assert all(isinstance(v, torch.Tensor) for v in data["state_dict"].values())
    assert {"loss_start", "loss_end", "clips_per_s", "wall_time_s"} <= set(data["summary"])


def test_a_checkpoint_of_another_scheme_is_rejected_with_both_configurations(trained):
    path = trained["moco"][0]
    with pytest.raises(CheckpointError) as err:
        byol.build(checkpoint=path)
    message = str(err.value)
    assert str(path) in message and "scheme 'moco'" in message and "encoder 'byol'" in message
    assert "norm: 'group'" in message and "temperature: 0.1" in message  # the checkpoint's configuration


def test_a_checkpoint_of_another_width_is_rejected_with_both_configurations(trained):
    path = trained["vae"][0]
    with pytest.raises(CheckpointError) as err:
        vae.build(checkpoint=path, width=16)
    message = str(err.value)
    assert str(path) in message and "width: 8 in the checkpoint, 16 requested" in message
    assert "{maxpool: False" in message and "width: 16" in message
    # a preset counts as asking for its options
    with pytest.raises(CheckpointError, match="width: 8 in the checkpoint, 64 requested"):
        moco.build(checkpoint=trained["moco"][0], preset="paper")


def test_matching_options_load_and_untrained_builds_need_no_checkpoint(trained):
    assert moco.build(checkpoint=trained["moco"][0], width=8, norm="group").options["width"] == 8
    assert vae.build(width=8).proj.out_features == 128
