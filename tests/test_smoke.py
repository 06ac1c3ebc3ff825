"""``offenc-bench smoke``: every stage once at a tiny size on a device, each printed with its device and
time; exit 0 only when all pass (CI runs it on the CPU; it is the first command on a GPU machine)."""

from __future__ import annotations

import json

import pytest
import torch

from offenc_bench.cli import main
from offenc_bench.run.tools import smoke

pytestmark = pytest.mark.slow


def test_smoke_on_the_cpu_passes_every_stage_and_names_its_device(tmp_path, capsys):
    assert main(["smoke", "--device", "cpu", "--out", str(tmp_path)]) == 0
    stages = json.loads((tmp_path / "smoke.json").read_text())
    names = [s["name"] for s in stages]
    assert names[:2] == ["corpus render", "pretraining plan"] and names[-2:] == [
        "report", "calibration (encoder rate, video codec)"]
    assert {f"pretrain {scheme}" for scheme in smoke.SCHEMES} <= set(names)
    assert "probe references" in names
    for kind in ("frozen RL random", "frozen RL moco", "frozen RL yolopv2", "end-to-end RL e2e", "control RL state"):
        assert any(n.startswith(kind) for n in names), (kind, names)
    assert all(s["status"] == "ok" and s["device"] == "cpu" and s["seconds"] >= 0 for s in stages)
    from offenc_bench.run.tools.calibration import read_calibration

    rates = read_calibration(tmp_path / "calibration.json")  # what plan --calibration reads
    assert rates.device == "cpu" and not rates.on_gpu
    assert rates.encoder_tflops > 0 and rates.decode_ms_per_clip > 0 and rates.encode_ms_per_frame > 0
    printed = capsys.readouterr()
    assert "smoke: PASS on cpu" in printed.err and "end-to-end RL e2e/avg1d_s" in printed.out


def test_a_failing_stage_fails_smoke_and_skips_the_stages_that_need_it(tmp_path, monkeypatch, capsys):
    import offenc_bench.pretrain.plan as loop

    monkeypatch.setattr(smoke, "SCHEMES", ("vae",))

    def broken(plan, *args, **kwargs):
        raise RuntimeError("CUDA error: out of memory (injected)")

    monkeypatch.setattr(loop, "run_plan", broken)
    assert main(["smoke", "--device", "cpu", "--out", str(tmp_path)]) == 1
    stages = {s["name"]: s["status"] for s in json.loads((tmp_path / "smoke.json").read_text())}
    assert stages["pretrain vae"] == "FAILED: RuntimeError: CUDA error: out of memory (injected)"
    assert stages["frozen RL vae/avg1d_s (train, evaluate, probe)"] == "skipped: needs pretrain vae"
    assert stages["frozen RL random/avg1d_s (train, evaluate, probe)"] == "ok" and stages["report"] == "ok"
    assert "smoke: FAIL (2 of" in capsys.readouterr().err


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_smoke_refuses_cuda_where_torch_sees_none(capsys):
    assert main(["smoke", "--device", "cuda:0"]) == 2
    assert "torch sees no CUDA device here" in capsys.readouterr().err
