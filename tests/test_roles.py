"""Roles as data: a suite's ``roles:`` says which rows are the floor, the baseline and the reference control;
runs record their role; the report's normalised AUC, P(improvement) and validity verdict follow the
recorded roles, and results written before roles were recorded get the default roles."""

from __future__ import annotations

import json
import textwrap

import pytest
from report_synthetic import write_run

from offenc_bench.contracts import role_of
from offenc_bench.plugins import get_registry
from offenc_bench.report.aggregate import Settings, board_verdicts, build_entries
from offenc_bench.report.load import load_runs
from offenc_bench.suite.errors import SuiteError
from offenc_bench.suite.load import load_suite

SUITE = textwrap.dedent(
    """\
    suite: roles
    routes: {file: routes_training.xml, ids: [31]}
    env: {name: highway, options: {image_size: 32}}
    encoders: [random, moco, e2e]
    heads: [avg2d_s]
    controls: [{encoder: state, head: fc_s}, {encoder: random, head: avg1d_s}]
    seeds: [0]
    num_envs: 2
    budget: {episodes: 2}
    """
)


def runs_of(tmp_path, text):
    path = tmp_path / "suite.yaml"
    path.write_text(text)
    return load_suite(path, (), get_registry()).runs()


def test_default_roles_are_random_the_floor_e2e_the_baseline_and_the_state_control_the_reference(tmp_path):
    roles = {(r.encoder.name, r.head.name): r.role for r in runs_of(tmp_path, SUITE)}
    assert roles == {("state", "fc_s"): "reference", ("random", "avg1d_s"): "control",
                     ("random", "avg2d_s"): "floor", ("moco", "avg2d_s"): "entry", ("e2e", "avg2d_s"): "baseline"}


def test_a_suite_names_its_own_roles(tmp_path):
    text = SUITE + "roles: {floor: moco, baseline: random, reference: random}\n"
    roles = {(r.encoder.name, r.head.name): r.role for r in runs_of(tmp_path, text)}
    assert roles == {("state", "fc_s"): "control", ("random", "avg1d_s"): "reference",
                     ("random", "avg2d_s"): "baseline", ("moco", "avg2d_s"): "floor", ("e2e", "avg2d_s"): "entry"}


@pytest.mark.parametrize(("roles", "message"), [
    ("{floor: byol}", "roles.floor: 'byol' is not among the suite's encoders (e2e, moco, random)"),
    ("{reference: moco}", "roles.reference: 'moco' is not among the suite's controls (random, state)"),
])
def test_a_role_naming_no_row_of_the_suite_is_refused_with_the_line_and_the_fix(tmp_path, roles, message):
    path = tmp_path / "suite.yaml"
    path.write_text(SUITE + f"roles: {roles}\n")
    with pytest.raises(SuiteError) as err:
        load_suite(path, (), get_registry())
    assert message in str(err.value)
    assert str(path) in str(err.value) and "name one of them or drop the field" in str(err.value)


def test_results_without_a_recorded_role_take_the_default_roles():
    assert role_of("random", False) == "floor" and role_of("e2e", False) == "baseline"
    assert role_of("state", True) == "reference" and role_of("oracle", True) == "control"
    assert role_of("moco", False) == "entry" and role_of("state", False) == "entry"


def board(tmp_path, roles: dict[tuple[str, str], str] | None):
    """A three-seed board: random, moco and byol on avg2d_s, a state and an oracle control (fc_s,
    avg2d_s); ``roles`` (encoder, head) -> role recorded in each result, None to record none."""
    rows = [("random", "avg2d_s", False), ("moco", "avg2d_s", False), ("byol", "avg2d_s", False),
            ("state", "fc_s", True), ("oracle", "avg2d_s", True)]
    for encoder, head, control in rows:
        for seed in range(3):
            role = None if roles is None else roles.get((encoder, head), "control" if control else "entry")
            write_run(tmp_path / "runs", "b", encoder, head, seed, schema=2, control=control, role=role)
    return {e.encoder: e for e in build_entries(load_runs([tmp_path / "runs"]).runs, Settings(resamples=200))}


def test_the_recorded_floor_and_reference_set_the_normalised_auc_and_the_verdict(tmp_path):
    legacy = board(tmp_path / "legacy", None)
    assert legacy["random"].auc.value == pytest.approx(0.0, abs=0.1)
    assert legacy["state"].auc.value == pytest.approx(1.0, abs=0.1)
    chosen = board(tmp_path / "chosen", {("moco", "avg2d_s"): "floor", ("oracle", "avg2d_s"): "reference",
                                        ("state", "fc_s"): "control"})
    assert chosen["moco"].auc.value == pytest.approx(0.0, abs=0.1)
    assert chosen["oracle"].auc.value == pytest.approx(1.0, abs=0.1)
    assert chosen["random"].auc.value != pytest.approx(legacy["random"].auc.value)
    [verdict] = board_verdicts(list(chosen.values()), Settings(resamples=200))
    assert "oracle/avg2d_s reaches" in verdict.text and "state/fc_s" not in verdict.text


def test_p_improvement_compares_against_the_recorded_baseline_then_the_floor(tmp_path):
    entries = board(tmp_path, {("byol", "avg2d_s"): "baseline", ("random", "avg2d_s"): "floor"})
    assert entries["moco"].baseline == "byol" and entries["random"].baseline == "byol"
    assert entries["byol"].baseline == "random"


def test_the_report_metadata_names_the_baselines_the_results_record(tmp_path):
    from offenc_bench.report.build import build_report

    board(tmp_path, {("byol", "avg2d_s"): "baseline", ("moco", "avg2d_s"): "floor"})
    build_report([tmp_path / "runs"], tmp_path / "report", Settings(resamples=200))
    meta = json.loads((tmp_path / "report" / "leaderboard.json").read_text())["metadata"]
    assert meta["settings"]["baselines"] == ["byol", "moco"]
    assert "first of byol, moco (other than" in meta["rules"]["probability_of_improvement"]
