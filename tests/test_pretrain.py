"""The shared pretraining loop: schedule, options, files, resume, checkpoint checks, CLI and suites.

Tiny configurations (width 8, 32 px, batch 4) on the moving-blob videos of ``synthetic_video``; the CLI
and suite tests read a small folder of PNG frame folders through ``offenc_bench.data``.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import textwrap
from pathlib import Path

import pytest
import torch
from offenc_bench_plugins.encoders import moco, vae
from synthetic_video import blob_batches, write_frame_folders

from offenc_bench.cli import main
from offenc_bench.plugins import get_registry
from offenc_bench.pretrain.checkpoints import (
    CheckpointError,
    identity,
    identity_key,
    read_encoder_checkpoint,
    resume_step,
    save_atomic,
)
from offenc_bench.pretrain.config import LOOP_FIELDS, LoopConfig, OptionError, split_settings
from offenc_bench.pretrain.loop import loader_seed, lr_at, pretrain

TINY = {"width": 8}


def spec_of(name: str):
    return get_registry().get("encoder", name)


def loop(**overrides):
    return {"steps": 10, "batch_size": 4, "checkpoint_every": 5, "device": "cpu", **overrides}


def blobs(name: str, batch_size: int = 4):
    sampling = spec_of(name).pretrain.sampling
    return lambda start: blob_batches(sampling, batch_size, 32, 0, start)


def run(name: str, out: Path, batches=None, resume: bool = True, scheme: dict | None = None, **overrides) -> Path:
    return pretrain(spec_of(name), TINY, scheme or {"queue_size": 16} if name == "moco" else scheme or {},
                    loop(**overrides), batches or blobs(name), out, resume, progress=False)


def losses_of(out: Path) -> list[float]:
    rows = list(csv.DictReader(out.with_name(out.stem + ".losses.csv").open()))
    return [float(r["loss"]) for r in rows]


class Interrupted(Exception):
    """Stands in for a crash or Ctrl-C in the middle of a run."""


def interrupted_after(batches, count: int):
    """``batches`` that fail when batch number ``count`` (0-based) is asked for."""
    def factory(start: int):
        for i, batch in enumerate(batches(start)):
            if i == count:
                raise Interrupted
            yield batch
    return factory


def never(start: int):
    raise AssertionError("the loop asked for batches although there was nothing to train")


# ----------------------------------------------------------------------------- schedule, options
def test_learning_rate_warms_up_linearly_then_decays_by_cosine():
    cfg = LoopConfig(steps=100, lr=1e-3, warmup_steps=10)
    assert lr_at(0, cfg) == pytest.approx(1e-4) and lr_at(9, cfg) == pytest.approx(1e-3)
    assert lr_at(10, cfg) == pytest.approx(1e-3)
    assert lr_at(55, cfg) == pytest.approx(0.5e-3)  # half way through the cosine
    assert lr_at(99, cfg) < 1e-6
    assert LoopConfig(steps=200).warmup == 10  # null warmup: 5% of the steps
    assert lr_at(0, LoopConfig(steps=5, warmup_steps=0)) == pytest.approx(1e-3)


@pytest.mark.parametrize(("options", "message"), [
    ({"stepz": 3}, "unknown loop option 'stepz'"),
    ({"steps": 0}, "'steps' must be an integer >= 1"),
    ({"lr": -1}, "'lr' must be a number > 0"),
    ({"weight_decay": "lots"}, "'weight_decay' must be a number >= 0"),
    ({"optimizer": "lamb"}, "'optimizer' must be one of ['adamw', 'sgd']"),
    ({"precision": "fp8"}, "'precision' must be one of"),
    ({"batch_size": True}, "'batch_size' must be an integer"),
    ({"augment": 3}, "'augment' must be a mapping or none"),
])
def test_loop_options_are_validated_by_name(options, message):
    with pytest.raises(OptionError) as err:
        LoopConfig.from_mapping(options)
    assert message in str(err.value) and err.value.key == next(iter(options))


def test_settings_split_into_loop_and_scheme_options_with_a_suggestion_for_typos():
    cfg, scheme = split_settings(spec_of("moco"), {"steps": 7, "temperature": 0.2, "image_size": 48})
    assert (cfg.steps, cfg.image_size) == (7, 48)
    assert scheme == {**moco.SCHEME_DEFAULTS, "temperature": 0.2}
    with pytest.raises(OptionError, match="did you mean 'queue_size'") as err:
        split_settings(spec_of("moco"), {"queue_sise": 8})
    assert err.value.key == "queue_sise"
    assert set(LOOP_FIELDS) == {f.name for f in LoopConfig.__dataclass_fields__.values()}


def test_identity_ignores_how_and_where_a_run_executes():
    base = {**LoopConfig().as_dict(), "sampling": "pair"}
    a = identity("moco", {"width": 8}, {}, {**base, "device": "cpu", "num_workers": 0, "data": "/a"}, "fp")
    b = identity("moco", {"width": 8}, {}, {**base, "device": "cuda", "num_workers": 4, "data": "/b"}, "fp")
    c = identity("moco", {"width": 8}, {}, {**base, "lr": 0.5}, "fp")
    assert identity_key(a) == identity_key(b) != identity_key(c)
    assert identity_key(a) != identity_key(identity("moco", {"width": 8}, {}, base, "other data"))
    assert loader_seed(3, 0) == 3 and loader_seed(3, 500) != loader_seed(3, 0)


# ----------------------------------------------------------------------------------------- files
def test_a_run_writes_checkpoint_curves_and_plot_and_no_resume_state(tmp_path):
    out = run("vae", tmp_path / "vae.pt")
    assert out == tmp_path / "vae.pt"
    data = torch.load(out, map_location="cpu", weights_only=True)
    assert {"format", "version", "scheme", "encoder_options", "scheme_options", "config", "data_fingerprint",
            "step", "state_dict"} <= set(data)
    assert data["step"] == 10 and data["config"]["device"] == "cpu" and data["data_fingerprint"] == ""
    rows = list(csv.DictReader((tmp_path / "vae.losses.csv").open()))
    assert [int(r["step"]) for r in rows] == list(range(1, 11))
    assert {"loss", "lr", "time_s", "mse", "kl"} <= set(rows[0])
    assert (tmp_path / "vae.losses.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (tmp_path / "vae.state.pt").exists()


@pytest.mark.parametrize("name", ["moco", "byol", "vae"])
def test_resume_continues_the_same_curve(tmp_path, name):
    straight = run(name, tmp_path / "straight" / "ck.pt")
    resumed = tmp_path / "resumed" / "ck.pt"
    with pytest.raises(Interrupted):
        run(name, resumed, interrupted_after(blobs(name), 7))  # dies in step 8; the state of step 5 is kept
    assert not resumed.exists() and resume_step(resumed) == 5
    assert len(losses_of(resumed)) == 5  # the curve so far is on disk too
    run(name, resumed)
    assert losses_of(resumed) == losses_of(straight)  # exactly: EMA, queue, BN, RNG and optimizer resumed
    a, b = (read_encoder_checkpoint(p)["state_dict"] for p in (straight, resumed))
    assert all(torch.equal(a[k], b[k]) for k in a)


def blobs_of_three_videos(start: int):
    """Pair blobs whose samples are labelled with 3 video ids, so queued keys of a query's video recur."""
    for step, batch in enumerate(blob_batches("pair", 4, 32, 0, start), start):
        yield {**batch, "video": (torch.arange(4) + step) % 3}


def test_moco_resume_restores_the_queued_keys_videos(tmp_path):
    straight = run("moco", tmp_path / "straight" / "ck.pt", blobs_of_three_videos)
    resumed = tmp_path / "resumed" / "ck.pt"
    with pytest.raises(Interrupted):
        run("moco", resumed, interrupted_after(blobs_of_three_videos, 7))
    run("moco", resumed, blobs_of_three_videos)
    assert losses_of(resumed) == losses_of(straight)  # the queue's videos were resumed with its keys
    unmasked = run("moco", tmp_path / "unmasked" / "ck.pt", blobs_of_three_videos,
                   scheme={"queue_size": 16, "same_video_negatives": True})
    assert losses_of(unmasked)[0] > losses_of(straight)[0]  # same start: more negatives, higher loss


def test_a_resume_state_of_another_configuration_is_refused(tmp_path):
    out = tmp_path / "ck.pt"
    with pytest.raises(Interrupted):
        run("vae", out, interrupted_after(blobs("vae"), 6))
    with pytest.raises(CheckpointError, match=r"config\.lr: 0\.001 there, 0\.002 now") as err:
        run("vae", out, lr=2e-3)
    assert "ck.state.pt" in str(err.value) and "--restart" in str(err.value)
    run("vae", out, resume=False, lr=2e-3)  # starting over is allowed
    assert read_encoder_checkpoint(out)["config"]["lr"] == 2e-3


def test_a_finished_checkpoint_is_not_retrained_but_can_be_replaced(tmp_path):
    out = run("vae", tmp_path / "ck.pt")
    stamp = out.stat().st_mtime_ns
    assert run("vae", out, never) == out and out.stat().st_mtime_ns == stamp
    with pytest.raises(CheckpointError, match="encoder_options.width: 8 there, 16 now"):
        pretrain(spec_of("vae"), {"width": 16}, {}, loop(), never, out, progress=False)
    run("vae", out, resume=False, steps=4)
    assert read_encoder_checkpoint(out)["step"] == 4


def test_a_non_finite_loss_stops_the_run_with_advice(tmp_path):
    def nan_clips(start):
        while True:
            yield {"clips": torch.full((4, 3, 4, 32, 32), math.nan)}

    with pytest.raises(FloatingPointError, match="loss is nan at step 1.*'lr'.*'grad_clip'"):
        run("vae", tmp_path / "ck.pt", nan_clips)


def test_an_iterator_that_ends_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="batch iterator ended at step 2 of 10"):
        run("vae", tmp_path / "ck.pt", lambda start: iter([next(blob_batches("clip", 4))] * 2))


def test_gradient_clipping_and_sgd_run(tmp_path):
    out = run("byol", tmp_path / "ck.pt", grad_clip=0.5, optimizer="sgd", steps=3)
    assert read_encoder_checkpoint(out)["config"]["optimizer"] == "sgd"


def test_autocast_runs_where_asked_and_keeps_fp32_weights(tmp_path):
    # CPU autocast in bf16 takes the same code path as CUDA's default (only the grad scaler is CUDA-only).
    # One step: the plumbing is under test, not bf16 numerics (on one CPU thread this tiny MoCo's second
    # bf16 step can overflow to NaN, which the loop reports as it should).
    data = read_encoder_checkpoint(run("moco", tmp_path / "ck.pt", precision="bf16", steps=1))
    assert data["summary"]["precision"] == "bfloat16"
    assert all(v.dtype == torch.float32 for v in data["state_dict"].values() if v.is_floating_point())


def test_checkpoint_files_that_are_not_ours_are_refused_by_name(tmp_path):
    with pytest.raises(CheckpointError, match="missing.pt: encoder checkpoint file not found"):
        moco.build(checkpoint=tmp_path / "missing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="garbage.pt: not a torch encoder checkpoint"):
        moco.build(checkpoint=garbage)
    foreign = tmp_path / "foreign.pt"
    torch.save({"model": {}}, foreign)
    with pytest.raises(CheckpointError, match="foreign.pt: not an offenc-bench encoder checkpoint"):
        moco.build(checkpoint=foreign)
    newer = tmp_path / "newer.pt"
    save_atomic({"format": "offenc-bench-encoder", "version": 99}, newer)
    with pytest.raises(CheckpointError, match="version 99 is newer"):
        vae.build(checkpoint=newer)


# ------------------------------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> Path:
    return write_frame_folders(tmp_path_factory.mktemp("data") / "frames", videos=4, frames=24, size=32)


CLI_TINY = ["--set", "width=8", "--set", "image_size=32", "--set", "batch_size=4", "--set", "num_workers=0",
            "--set", "stride=1"]


def test_cli_pretrain_end_to_end(frames, tmp_path, capsys):
    out = tmp_path / "moco.pt"
    argv = ["pretrain", "--scheme", "moco", "--data", str(frames), "--out", str(out), "--steps", "4",
            "--set", "queue_size=8", *CLI_TINY]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert f"{out}: moco encoder, 4 steps" in printed and "clips/s" in printed
    data = read_encoder_checkpoint(out)
    assert data["scheme_options"]["queue_size"] == 8 and data["config"]["image_size"] == 32
    assert data["scheme_options"]["same_video_negatives"] is False  # the pair batches' videos are masked
    assert len(data["data_fingerprint"]) == 64 and data["config"]["data"] == str(frames)
    assert (tmp_path / "moco.losses.png").exists()
    encoder = moco.build(checkpoint=out)
    assert tuple(encoder(torch.rand(2, 3, 4, 32, 32))["fmap"].shape) == (2, 64, 1, 2, 2)
    stamp = out.stat().st_mtime_ns
    assert main(argv) == 0 and out.stat().st_mtime_ns == stamp  # done already: nothing retrained


def test_cli_set_routes_loop_scheme_and_encoder_options():
    from offenc_bench.cli.pretrain import pretrain_inputs

    encoder, settings = pretrain_inputs(
        spec_of("moco"), ["width=8", "encoder.seed=3", "seed=5", "temperature=0.2", "augment.hue=0.2"], 7)
    assert encoder == {"width": 8, "seed": 3}
    assert settings == {"seed": 5, "temperature": 0.2, "augment": {"hue": 0.2}, "steps": 7}


@pytest.mark.parametrize(("args", "message"), [
    (["--scheme", "mocco"], "unknown pretraining scheme 'mocco'; did you mean 'moco'?"),
    (["--scheme", "random"], "encoder 'random' is not pretrained offline (schemes: byol"),
    (["--set", "temperatur=0.2"], "--set temperatur: encoder 'moco': unknown encoder option 'temperatur'"),
    (["--set", "temperature=-1"], "--set temperature: moco scheme: moco option 'temperature' must be a positive"),
    (["--set", "lr=abc"], "--set lr: loop option 'lr' must be a number > 0, got 'abc'"),
    (["--set", "augment.hu=0.1"], "--set augment: unknown augment option 'hu'"),
    (["--set", "split=val"], "--data: pretraining data"),
    (["--data", "/nonexistent/videos"], "does not exist"),
    (["--set", "nonsense"], "expected dotted.key=value"),
])
def test_cli_pretrain_errors_exit_2_naming_the_field(frames, tmp_path, capsys, args, message):
    base = {"--scheme": "moco", "--data": str(frames), "--out": str(tmp_path / "x.pt")}
    flags = dict(zip(args[::2], args[1::2], strict=True))
    argv = ["pretrain"]
    for flag, value in {**base, **{k: v for k, v in flags.items() if k != "--set"}}.items():
        argv += [flag, value]
    if "--set" in flags:
        argv += ["--set", flags["--set"]]
    assert main(argv) == 2
    err = " ".join(capsys.readouterr().err.split())  # rich wraps long lines
    assert message in err, err
    assert not (tmp_path / "x.pt").exists()


# ----------------------------------------------------------------------------------------- suites
SUITE = textwrap.dedent(
    """\
    suite: pretrain-tiny
    routes: {file: routes_training.xml, ids: ["31"]}
    env: {name: highway, options: {image_size: 32}}
    episode: {max_steps: 20}
    encoders:
      - name: vae
        options: {width: 8}
        pretrain:
          data: frames
          steps: 4
          batch_size: 4
          num_workers: 0
          stride: 1
    heads: [avg1d_s]
    algorithm: {name: ppo, options: {num_steps_per_env: 16}}
    seeds: [0]
    num_envs: 2
    budget: {episodes: 2}
    evaluation: {max_steps: 20}
    """
)


@pytest.fixture(scope="module")
def suite_run(frames, tmp_path_factory):
    """The tiny suite with a pretrain block, run once (data folder next to the suite file)."""
    root = frames.parent
    suite = root / "suite.yaml"
    suite.write_text(SUITE)
    assert main(["run", str(suite), "--out", str(root / "out")]) == 0
    return suite, root / "out"


def test_suite_pretrains_the_block_once_into_the_cache(suite_run):
    suite, out = suite_run
    [checkpoint] = (out / "checkpoints").glob("vae-*.pt")
    data = read_encoder_checkpoint(checkpoint)
    assert data["step"] == 4 and data["config"]["image_size"] == 32  # the env's image size by default
    [result] = (out / "pretrain-tiny").glob("*/result.json")
    config = json.loads(result.read_text())["config"]
    assert config["encoder_checkpoint"] == checkpoint.stem
    provenance = json.loads(result.read_text())["provenance"]
    assert provenance["encoder_checkpoint_sha256"] == hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    assert config["encoder"]["pretrain"]["steps"] == 4


def test_suite_rerun_skips_pretraining_and_runs(suite_run, capsys):
    suite, out = suite_run
    [checkpoint] = (out / "checkpoints").glob("vae-*.pt")
    stamp = checkpoint.stat().st_mtime_ns
    assert main(["run", str(suite), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "pretrained checkpoint cached, skipped" in err and "finished earlier, skipped" in err
    assert checkpoint.stat().st_mtime_ns == stamp
    # without the cached file, finished runs still need no pretraining
    moved = checkpoint.with_suffix(".bak")
    checkpoint.rename(moved)
    try:
        assert main(["run", str(suite), "--out", str(out)]) == 0
        assert "every run using it is finished; not pretraining" in capsys.readouterr().err
        assert not checkpoint.exists()
    finally:
        moved.rename(checkpoint)


def test_validate_reports_the_pretrain_block(suite_run, capsys):
    suite, _ = suite_run
    assert main(["validate", str(suite)]) == 0
    out = capsys.readouterr().out
    assert "pretrain vae: 4 steps at 32 px" in out and "(4 videos) -> OUT/checkpoints/vae-" in out


def test_suite_checkpoint_entries_load_relative_to_the_suite_and_are_checked(suite_run, capsys):
    suite, out = suite_run
    [checkpoint] = (out / "checkpoints").glob("vae-*.pt")
    relative = checkpoint.relative_to(suite.parent)
    good = suite.with_name("ckpt.yaml")
    good.write_text(SUITE.replace(SUITE[SUITE.index("    pretrain:"):SUITE.index("heads:")],
                                  f"    checkpoint: {relative}\n"))
    assert main(["validate", str(good)]) == 0
    wrong = suite.with_name("wrong.yaml")
    wrong.write_text(good.read_text().replace("name: vae", "name: moco"))
    assert main(["validate", str(wrong)]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "wrong.yaml:8: encoders[0].checkpoint" in err and "scheme 'vae'" in err and "encoder 'moco'" in err


@pytest.mark.parametrize(("old", "new", "message"), [
    ("      steps: 4\n", "      stepz: 4\n", "wrong.yaml:10: encoders[0].pretrain.stepz: unknown pretraining "
                                           "option 'stepz'; did you mean 'steps'?"),
    ("      data: frames\n", "      data: nowhere\n", "wrong.yaml:9: encoders[0].pretrain.data: pretraining data"),
    ("  - name: vae\n", "  - name: random\n",
     "wrong.yaml:8: encoders[0].pretrain: encoder 'random' has no pretraining scheme; schemes: byol, dpc, moco"),
    ("    options: {width: 8}\n", "    options: {width: 8}\n    checkpoint: x.pt\n",
     "wrong.yaml:6: encoders[0]: Value error, give `checkpoint` (a file to load) or `pretrain`"),
    ("      batch_size: 4\n", "      batch_size: 4\n      beta: -1\n",
     "wrong.yaml:12: encoders[0].pretrain.beta: vae scheme: vae option 'beta' must be a number >= 0"),
])
def test_bad_pretrain_blocks_are_suite_errors_with_file_line_and_field(frames, capsys, old, new, message):
    wrong = frames.parent / "wrong.yaml"
    assert old in SUITE
    wrong.write_text(SUITE.replace(old, new))
    assert main(["validate", str(wrong)]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert message in err, err


def test_entries_without_weights_keep_their_run_ids():
    from offenc_bench.suite.schema import EncoderRef, PluginRef

    ref = EncoderRef(name="random", options={"width": 16})
    assert ref.identity() == PluginRef(name="random", options={"width": 16}).model_dump()


def test_two_renders_and_two_pretrainings_with_the_default_threads_and_workers_give_identical_weights(tmp_path):
    from offenc_bench.data.corpus import make_videos

    weights = []
    for name in ("first", "second"):
        corpus = tmp_path / name
        make_videos(corpus, hours=10 / 3600, image_size=32, video_seconds=5, seed=5, progress=False)
        out = tmp_path / f"{name}.pt"
        # the loop's default loader workers (2) and torch's default threads: no --set num_workers
        assert main(["pretrain", "--scheme", "moco", "--data", str(corpus), "--out", str(out), "--steps", "3",
                     "--set", "width=8", "--set", "image_size=32", "--set", "batch_size=4",
                     "--set", "queue_size=8"]) == 0
        weights.append(read_encoder_checkpoint(out)["weights_sha256"])
    videos = [sorted((tmp_path / n / "videos").iterdir()) for n in ("first", "second")]
    assert [p.read_bytes() for p in videos[0]] == [p.read_bytes() for p in videos[1]]
    assert len(weights[0]) == 64 and weights[0] == weights[1]
