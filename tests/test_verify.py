"""``offenc-bench verify``: the comparison rules, and the whole command on its packaged suite."""

from __future__ import annotations

import copy
import json

import pytest

from offenc_bench.cli import main
from offenc_bench.run.tools.verify import (
    REFERENCE_RESOURCE,
    SUITE_RESOURCE,
    TOLERANCES,
    compare,
    load_reference,
    load_results,
    packaged,
    run_key,
    run_mean_reward,
    run_numbers,
)
from offenc_bench.suite.load import load_suite

NUMBERS = {
    "episodes": 60,
    "curve": [-34.0, -33.0, -30.0, -28.0],
    "lane_invasions": 150,
    "collisions": 50,
    "records": {"RouteScenario_31": {"score_route": 5.0, "score_penalty": 0.6, "score_composed": 3.0}},
}
REFERENCE = {"suite": "verify", "commit": "abc", "tolerances": TOLERANCES, "runs": {"random/avg2d_s/s0": NUMBERS}}


def test_identical_numbers_pass_and_each_kind_of_difference_fails():
    assert all(c.passed for c in compare(REFERENCE, {"random/avg2d_s/s0": NUMBERS}))
    for change, quantity in [
        (lambda n: n["curve"].__setitem__(2, -30.0 + TOLERANCES["curve_reward_abs"] + 1),
         "reward, quarter 3 of the episodes"),
        # every quarter a little better: each inside its tolerance, the run's mean reward beyond its own
        (lambda n: n.__setitem__("curve", [q + 5.0 for q in n["curve"]]), "mean reward per episode"),
        # counts 10 points beyond their relative tolerance
        (lambda n: n.__setitem__("episodes", round(60 * (1.1 + TOLERANCES["episodes_rel"]))), "episodes"),
        (lambda n: n.__setitem__("collisions", round(50 * (1.1 + TOLERANCES["events_rel"]))), "collisions (sum)"),
        (lambda n: n["records"]["RouteScenario_31"].__setitem__("score_composed", 30.0),
         "route RouteScenario_31 score_composed"),
    ]:
        numbers = copy.deepcopy(NUMBERS)
        change(numbers)
        failed = [c.quantity for c in compare(REFERENCE, {"random/avg2d_s/s0": numbers}) if not c.passed]
        assert failed == [quantity]
    small = copy.deepcopy(NUMBERS)
    small["curve"][0] += TOLERANCES["curve_reward_abs"] / 2  # inside the tolerance
    assert all(c.passed for c in compare(REFERENCE, {"random/avg2d_s/s0": small}))
    missing = compare(REFERENCE, {"other/avg2d_s/s0": NUMBERS})
    assert [(c.run, c.quantity, c.passed) for c in missing] == [
        ("random/avg2d_s/s0", "run present", False), ("other/avg2d_s/s0", "run in the reference", False)]


def test_an_exact_run_fails_on_any_difference_even_one_inside_the_tolerances():
    reference = {**REFERENCE, "exact": ["random/avg2d_s/s0"]}
    assert all(c.passed and c.tolerance == "exact" for c in compare(reference, {"random/avg2d_s/s0": NUMBERS}))
    nudged = copy.deepcopy(NUMBERS)
    nudged["curve"][1] += 0.01
    failed = [c.quantity for c in compare(reference, {"random/avg2d_s/s0": nudged}) if not c.passed]
    assert failed == ["mean reward per episode", "reward, quarter 2 of the episodes"]
    assert all(c.passed for c in compare(REFERENCE, {"random/avg2d_s/s0": nudged}))  # not exact: tolerated


def test_the_shipped_reference_compares_the_state_control_exactly():
    assert load_reference()["exact"] == ["state/fc_s/s0"]


def test_the_run_mean_reward_weights_the_quarters_by_their_sizes():
    episodes = [{"reward": float(-i), "lane_invasions": 0, "collisions": 0} for i in range(10)]  # blocks 2, 3, 2, 3
    numbers = run_numbers({"episodes": episodes, "records": []})
    assert run_mean_reward(numbers) == pytest.approx(-4.5)  # the mean of 0..-9, not of the quarter means
    assert run_mean_reward({"episodes": 0, "curve": [None] * 4}) is None


def test_run_numbers_cut_the_curve_into_quarters():
    episodes = [{"reward": float(-i), "lane_invasions": 1, "collisions": 0} for i in range(8)]
    numbers = run_numbers({"episodes": episodes, "records": []})
    assert numbers["curve"] == [-0.5, -2.5, -4.5, -6.5] and numbers["lane_invasions"] == 8


def test_the_shipped_reference_covers_the_shipped_suite():
    suite = load_suite(packaged(SUITE_RESOURCE))
    reference = load_reference()
    assert sorted(reference["runs"]) == sorted(f"{r.encoder.name}/{r.head.name}/s{r.seed}" for r in suite.runs())
    assert reference["commit"] and not reference["commit"].endswith("+dirty")
    assert set(reference["tolerances"]) == set(TOLERANCES)
    assert packaged(REFERENCE_RESOURCE).is_file()


@pytest.mark.slow
def test_verify_passes_on_its_own_reference_and_fails_on_a_hand_edited_result(tmp_path, capsys):
    out, reference = tmp_path / "verify", tmp_path / "reference.json"
    assert main(["verify", "--out", str(out), "--write-reference", str(reference)]) == 0
    assert main(["verify", "--out", str(out), "--reference", str(reference)]) == 0
    err = capsys.readouterr().err
    assert "verify: PASS" in err and "every one equal to it" in err
    assert json.loads(reference.read_text())["exact"] == ["state/fc_s/s0"]

    # a collision penalty of -20 instead of -30 fails both parts: the state control's exact numbers, and the
    # pixel row's mean reward beyond its tolerance (the same episodes rescored; retrained, they differ more)
    rescored = {}
    for data in load_results(out / "verify"):
        for episode in data["episodes"]:
            episode["reward"] += 10.0 * episode["collisions"]
        rescored[run_key(data)] = run_numbers(data)
    failed = {(c.run, c.quantity) for c in compare(json.loads(reference.read_text()), rescored) if not c.passed}
    assert {("random/avg2d_s/s0", "mean reward per episode"), ("state/fc_s/s0", "mean reward per episode")} <= failed

    # a number moved inside its tolerance passes, and the summary says not every number is equal
    nudged = json.loads(reference.read_text())
    nudged["runs"]["random/avg2d_s/s0"]["curve"][0] += 1.0
    nudged_file = tmp_path / "nudged.json"
    nudged_file.write_text(json.dumps(nudged))
    assert main(["verify", "--out", str(out), "--reference", str(nudged_file)]) == 0
    err = capsys.readouterr().err
    assert "verify: PASS" in err and "equal to it, 2 not (another CPU type" in " ".join(err.split())

    # a number moved beyond its tolerance fails the comparison
    moved = json.loads(reference.read_text())
    moved["runs"]["random/avg2d_s/s0"]["curve"][0] += TOLERANCES["curve_reward_abs"] + 1
    reference.write_text(json.dumps(moved))
    assert main(["verify", "--out", str(out), "--reference", str(reference)]) == 1
    assert "FAIL random/avg2d_s/s0 reward, quarter 1 of the episodes" in capsys.readouterr().out

    # a result edited by hand (finished runs are reused) fails its digest
    result = next(out.glob("verify/random-*/result.json"))
    data = json.loads(result.read_text())
    data["episodes"][0]["reward"] = 0.0
    result.write_text(json.dumps(data))
    assert main(["verify", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "verify: FAIL" in err and str(result.name) in err and "digest" in err
