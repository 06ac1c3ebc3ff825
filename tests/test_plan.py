"""``offenc-bench plan``: the runs, pretrainings and resources of a suite, and a predicted wall time whose
parts come from measurements made here (env steps timed, encoder FLOPs counted)."""

from __future__ import annotations

import textwrap

import pytest

from offenc_bench.cli import main
from offenc_bench.plugins import get_registry
from offenc_bench.run.plan import Machine, Task, _slots, bottleneck, flops_of, plan_suite, schedule
from offenc_bench.suite.config import ResourcesConfig, load_suite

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
    monkeypatch.setattr("offenc_bench.run.plan_cli.usable_cores", lambda: 2)
    monkeypatch.setattr("offenc_bench.run.plan_cli.os.getloadavg", lambda: (0.1, 0.1, 0.1))
    assert main(["plan", str(path)]) == 0
    out = capsys.readouterr().out
    assert "busy" not in out
    assert "6 runs, each 1 CPU(s) and 0.5 GPU(s): 2 at once" in out and "(the suite's compute_budget)" in out
    assert "predicted wall time:" in out and "basis: env steps timed here" in out
    assert "compute budget: 1000 h" in out and "fits" in out
    # timings taken beside other work are flagged (a busy 2-core machine made a 7-minute run read 3 hours)
    monkeypatch.setattr("offenc_bench.run.plan_cli.os.getloadavg", lambda: (1.5, 1.5, 1.5))
    assert main(["plan", str(path), "--set", "compute_budget.hours=0.0001"]) == 0
    out = capsys.readouterr().out
    assert "does not fit" in out
    assert "warning: this machine is busy (1-minute load 1.5 on 2 cores" in out and "plan again on an idle machine" in out
    assert main(["plan", str(path), "--nodes", "0"]) == 2
    assert "--nodes 0: must be at least 1" in capsys.readouterr().err


def test_encoders_are_timed_on_the_runs_own_thread_count(tmp_path, monkeypatch):
    import torch

    from offenc_bench.run import plan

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
