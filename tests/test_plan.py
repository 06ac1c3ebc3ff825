"""``offenc-bench plan``: the runs, pretrainings and resources of a suite, and a predicted wall time whose
parts come from measurements made here (env steps timed, encoder FLOPs counted)."""

from __future__ import annotations

import textwrap

import pytest

from offenc_bench.cli import main
from offenc_bench.plugins import get_registry
from offenc_bench.run.tools.plan import Machine, Task, _slots, bottleneck, flops_of, plan_suite, schedule
from offenc_bench.suite.schema import ResourcesConfig
from offenc_bench.suite.load import load_suite

SUITE = textwrap.dedent("""\
    suite: plan-test
    routes: {file: routes_training.xml, ids: ["31"]}
    env: {name: highway, options: {image_size: 32}}
    encoders: [{name: random, options: {width: 8}}, {name: e2e, options: {width: 8}}]
    heads: [avg1d_s]
    controls: [{encoder: state, head: fc_s}]
    seeds: [0, 1]
    num_envs: 2
    budget: {env_steps: 10000}
    evaluation: {max_steps: 50}
    resources: {cpus: 1, gpus: 0.5}
    compute_budget: {hours: 1000, gpus: 1, cpus: 4}
    """)


def test_slots_follow_the_scarcer_resource_and_packing_is_longest_first():
    assert _slots(Machine(gpus=8, cpus=100), ResourcesConfig(cpus=1, gpus=0.125)) == 64
    assert _slots(Machine(gpus=8, cpus=40), ResourcesConfig(cpus=1, gpus=0.125)) == 40
    assert _slots(Machine(gpus=0, cpus=16, nodes=3), ResourcesConfig(cpus=4)) == 12
    two_cpus = Machine(gpus=0, cpus=2)
    # in order, each as soon as 1 of the 2 CPUs is free: 3 and 3, then 2, 2, 2
    assert schedule([Task(s, 1, 0) for s in (3.0, 3.0, 2.0, 2.0, 2.0)], two_cpus) == 7.0
    # a run waits for the pretraining it needs; one that needs none starts beside it
    tasks = [Task(10.0, 1, 0), Task(1.0, 1, 0, after=0), Task(4.0, 1, 0)]
    assert schedule(tasks, two_cpus) == 11.0
    # GPUs are the scarcer resource: 4 runs of half a GPU on 1 GPU run two at a time
    assert schedule([Task(1.0, 1, 0.5)] * 4, Machine(gpus=1, cpus=16)) == 2.0
    assert schedule([], two_cpus) == 0.0
    with pytest.raises(ValueError, match="more than one node has"):
        schedule([Task(1.0, 4, 0)], two_cpus)


def test_flops_are_counted_per_multiply_add():
    import torch

    assert flops_of(torch.nn.Linear(10, 4, bias=False), torch.zeros(1, 10)) == 2 * 10 * 4


def test_plan_measures_each_cell_and_predicts_from_its_parts(tmp_path):
    path = tmp_path / "suite.yaml"
    path.write_text(SUITE)
    suite = load_suite(path, registry=get_registry())
    on_gpu = plan_suite(suite, get_registry(), Machine(gpus=1, cpus=4, gpu_tflops=50.0))
    assert len(on_gpu.runs) == 6 and on_gpu.slots == 2  # half a GPU each
    by_encoder = {run.spec.encoder.name: run for run in on_gpu.runs}
    random, e2e, state = by_encoder["random"], by_encoder["e2e"], by_encoder["state"]
    assert random.steps == 10000 and random.eval_steps == 50
    assert random.cost.env_s > 0 and random.cost.encoder_gflop > 0 and state.cost.encoder_gflop == 0
    assert e2e.cost.update_s > 10 * random.cost.update_s  # its update backpropagates through the encoder
    # the GPU share sets the encoder's time: twice the TFLOP/s, half the time
    faster = plan_suite(suite, get_registry(), Machine(gpus=1, cpus=4, gpu_tflops=100.0))
    assert faster.runs[2].cost.encoder_s == pytest.approx(random.cost.encoder_s / 2, rel=1e-6)
    # (not the total: each plan times the env anew, and a busy machine moves that)
    assert sum(r.parts["encoder"] for r in faster.runs) < sum(r.parts["encoder"] for r in on_gpu.runs)
    # on a CPU-only machine the runs use the CPU, at the rate measured here
    on_cpu = plan_suite(suite, get_registry(), Machine(gpus=0, cpus=4))
    assert on_cpu.slots == 4 and on_cpu.runs[2].cost.encoder_s > random.cost.encoder_s
    part, share = bottleneck(on_gpu)
    assert part in ("env", "encoder", "update", "evaluation") and 0 < share <= 1


def test_plan_command_prints_the_prediction_its_basis_and_the_budget_verdict(tmp_path, capsys, monkeypatch):
    path = tmp_path / "suite.yaml"
    path.write_text(SUITE)
    monkeypatch.setattr("offenc_bench.cli.plan.usable_cores", lambda: 2)
    monkeypatch.setattr("offenc_bench.cli.plan.os.getloadavg", lambda: (0.1, 0.1, 0.1))
    assert main(["plan", str(path)]) == 0
    out = capsys.readouterr().out
    assert "busy" not in out
    assert "6 runs, each 1 CPU(s) and 0.5 GPU(s): 2 at once" in out and "(the suite's compute_budget)" in out
    assert "predicted wall time:" in out and "measured here: env steps timed" in out
    assert "compute budget: 1000 h" in out and "fits" in out
    # timings taken beside other work are flagged (a busy 2-core machine made a 7-minute run read 3 hours)
    monkeypatch.setattr("offenc_bench.cli.plan.os.getloadavg", lambda: (1.5, 1.5, 1.5))
    assert main(["plan", str(path), "--set", "compute_budget.hours=0.0001"]) == 0
    out = capsys.readouterr().out
    assert "does not fit" in out
    assert "warning: this machine is busy (1-minute load 1.5 on 2 cores" in out and "plan again on an idle machine" in out
    assert main(["plan", str(path), "--nodes", "0"]) == 2
    assert "--nodes 0: must be at least 1" in capsys.readouterr().err


def test_encoders_are_timed_on_the_runs_own_thread_count(tmp_path, monkeypatch):
    import torch

    from offenc_bench.run.tools import plan

    seen: list[int] = []
    real = plan._timed

    def spy(fn, repeats):
        seen.append(torch.get_num_threads())
        return real(fn, repeats)

    monkeypatch.setattr(plan, "_timed", spy)
    path = tmp_path / "suite.yaml"
    path.write_text(SUITE)  # resources.cpus: 1
    threads_before = torch.get_num_threads()
    torch.set_num_threads(2)  # a machine with more threads than the run has cores
    try:
        result = plan_suite(load_suite(path, registry=get_registry()), get_registry(), Machine(gpus=0, cpus=4))
        threads_after = torch.get_num_threads()
    finally:
        torch.set_num_threads(threads_before)
    assert seen and set(seen) == {1}  # a one-core run's encoder, timed on one thread, not on both
    assert threads_after == 2  # and the machine's setting is given back
    assert result.measured_here["encoders timed on"] == "1 thread(s)"


def test_plan_counts_the_corpus_the_probe_references_and_each_entrys_probe(tmp_path):
    path = tmp_path / "suite.yaml"
    path.write_text(SUITE.replace("seeds: [0, 1]\n", "seeds: [0, 1]\n"
                                  "corpus: {dir: videos, hours: 0.01, image_size: 32}\n"
                                  "probe: {data: videos, clips: 64, supervised_steps: 10}\n"))
    suite = load_suite(path, registry=get_registry())
    plan = plan_suite(suite, get_registry(), Machine(gpus=1, cpus=4))
    work = {name: (seconds, basis) for name, seconds, basis in plan.side_work}
    assert set(work) == {"corpus render", "probe references (width 8, 32 px)", "probe of random",
                         "probe of e2e (2 runs, in all)"}, work
    assert work["corpus render"][1].startswith("360 frames x")  # 0.01 h at 10 fps
    assert "10 steps x 32 x 4 passes + 160 clips" in work["probe references (width 8, 32 px)"][1]
    random_runs = [r for r in plan.runs if r.spec.encoder.name == "random"]
    # the first random run computes the references and random's probe; the other seed reads both cached
    assert random_runs[0].probe_s > 0 and random_runs[1].probe_s == 0
    assert all(r.probe_s > 0 for r in plan.runs if r.spec.encoder.name == "e2e")  # probed after its training
    assert all(r.probe_s == 0 for r in plan.runs if r.spec.control)
    assert plan.seconds >= work["corpus render"][0]


PRETRAINED = SUITE.replace(
    "encoders: [{name: random, options: {width: 8}}, {name: e2e, options: {width: 8}}]",
    "corpus: {dir: videos, hours: 0.01, image_size: 32}\n"
    "encoders: [{name: random, options: {width: 8}},\n"
    "           {name: moco, options: {width: 8}, pretrain: {data: videos, steps: 20000, batch_size: 64}}]")


def _calibration(tmp_path, device="cuda:0 (NVIDIA H100 80GB HBM3)", tflops=123.0, decode_ms=2.0):
    from offenc_bench.run.tools.calibration import Calibration

    path = tmp_path / "calibration.json"
    Calibration(device=device, encoder_tflops=tflops, encoder_batch=32, image_size=128, encode_ms_per_frame=1.0,
                decode_ms_per_clip=decode_ms, host="gpu-node-1", when="2026-12-24 10:00 UTC").write(path)
    return path


def test_pretraining_counts_decoding_in_its_loader_workers_beside_the_compute(tmp_path):
    from offenc_bench.run.tools.calibration import read_calibration

    path = tmp_path / "suite.yaml"
    path.write_text(PRETRAINED)
    suite = load_suite(path, registry=get_registry())
    slow = read_calibration(_calibration(tmp_path, decode_ms=200.0))  # decoding far slower than the GPU
    fast = read_calibration(_calibration(tmp_path, decode_ms=0.001))
    by = {}
    for name, calibration in (("slow", slow), ("fast", fast)):
        plan = plan_suite(suite, get_registry(), Machine(gpus=1, cpus=4), calibration=calibration)
        [(scheme, seconds, basis)] = plan.pretrainings
        by[name] = (seconds, basis)
    # 20000 steps x 64 x 2 clips x 200 ms at 32 px (scaled from 128 px: 1/16); the loop's 2 loader workers
    # share the task's one CPU (resources.cpus: 1), so they decode as one
    assert by["slow"][0] == pytest.approx(20000 * 64 * 2 * 0.2 / 16, rel=1e-6)
    assert "on 1 loader worker(s)" in by["slow"][1]
    assert "decoding bounds it" in by["slow"][1] and "measured by smoke on gpu-node-1, scaled to 32 px" in by["slow"][1]
    assert "compute bounds it" in by["fast"][1] and by["fast"][0] < by["slow"][0]


def test_speed_up_names_factors_that_make_the_plan_fit(tmp_path):
    from offenc_bench.run.tools.plan import speed_up

    path = tmp_path / "suite.yaml"
    path.write_text(PRETRAINED)
    plan = plan_suite(load_suite(path, registry=get_registry()), get_registry(), Machine(gpus=1, cpus=4))
    budget = plan.seconds * 0.8
    options = speed_up(plan, budget)
    able = [(lever, factor) for lever, factor, _ in options if factor is not None]
    assert able, options
    for lever, factor in able:
        assert plan.wall_time({lever: factor}) <= budget * (1 + 1e-6)  # enough
        assert plan.wall_time({lever: factor * 0.98}) > budget  # and not much more than enough
    assert [f for _, f in able] == sorted(f for _, f in able)
    assert plan.wall_time() == pytest.approx(plan.seconds)


def test_plan_reads_a_calibration_and_checks_every_declared_machine(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("offenc_bench.cli.plan.os.getloadavg", lambda: (0.1, 0.1, 0.1))
    path = tmp_path / "suite.yaml"
    path.write_text(SUITE.replace("compute_budget: {hours: 1000, gpus: 1, cpus: 4}",
                                  "compute_budget:\n  - {hours: 1000, gpus: 1, cpus: 4}\n"
                                  "  - {hours: 0.0001, gpus: 1, cpus: 2}"))
    calibration = _calibration(tmp_path)
    assert main(["plan", str(path), "--calibration", str(calibration)]) == 0
    printed = capsys.readouterr()
    out = " ".join(printed.out.split())
    assert "calibration " in out and "123.00 TFLOP/s on cuda:0 (NVIDIA H100 80GB HBM3)" in out
    assert "1 GPU(s) at 123 TFLOP/s each (measured by smoke on cuda:0 (NVIDIA H100 80GB HBM3)" in out
    assert "compute budget: 1000 h on 1 x 4 CPUs, 1 GPUs: fits" in out
    assert "compute budget: 0.0001 h on 1 x 2 CPUs, 1 GPUs: does not fit" in out and "to fit, " in out
    assert printed.err.count("timing encoder random") == 1  # the second machine reuses what was timed
    # without one, the GPU's rate is said to be assumed
    assert main(["plan", str(path)]) == 0
    assert "50 TFLOP/s each (assumed;" in " ".join(capsys.readouterr().out.split())
    (tmp_path / "bad.json").write_text("{}")
    assert main(["plan", str(path), "--calibration", str(tmp_path / "bad.json")]) == 2
    assert "not an offenc-bench calibration" in capsys.readouterr().err
