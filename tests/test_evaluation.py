"""Evaluation episodes: pinned routes and starts, deterministic, events that match the env's info."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from offenc_bench.contracts import RewardCoefficients
from offenc_bench.plugins import get_registry
from offenc_bench.run.scoring.evaluation import run_evaluation
from offenc_bench.suite.routes import load_routes, resolve_route_file

ROUTES = load_routes(resolve_route_file("routes_training.xml"))


def make_env(max_steps=40):
    spec = get_registry().get("env", "highway")
    return lambda: spec.make(routes=[ROUTES["31"], ROUTES["35"]], max_steps=max_steps,
                             reward=RewardCoefficients(), image_size=32)


def constant(steer):
    return lambda obs: torch.full((obs["policy"].shape[0], 1), steer)


@pytest.fixture(scope="module")
def tiny():
    registry = get_registry()
    encoder = registry.get("encoder", "random").build(width=8).eval()
    return encoder, registry.get("head", "avg1d_s")


def test_each_route_is_driven_from_its_start_in_order(tiny):
    encoder, head = tiny
    episodes = run_evaluation(constant(0.0), make_env(), encoder, head, ["31", "35"], episodes_per_route=2,
                              seed=0)
    assert [(e.route_id, e.repetition) for e in episodes] == [("31", 0), ("31", 1), ("35", 0), ("35", 1)]
    for e in episodes:
        assert 1 <= e.steps <= 40
        # from the route start, completion is the distance driven along the route over its length
        assert 0 < e.route_completion <= e.distance_m / ROUTES[e.route_id].length + 0.01


def test_evaluation_is_reproducible_for_a_run_seed(tiny):
    encoder, head = tiny
    first = run_evaluation(constant(0.3), make_env(), encoder, head, ["35"], seed=4)
    again = run_evaluation(constant(0.3), make_env(), encoder, head, ["35"], seed=4)
    assert first == again


def test_a_hard_steer_logs_the_invasions_and_the_barrier_collision(tiny):
    encoder, head = tiny
    [e] = run_evaluation(constant(1.0), make_env(max_steps=400), encoder, head, ["31"], seed=0)
    assert e.terminated and e.collisions == 1
    assert e.lane_invasions >= 1  # it crossed markings on its way to the barrier
    kinds = [event["kind"] for event in e.events]
    assert kinds[-1] == "collision" and e.events[-1]["with"] == "layout" and e.events[-1]["step"] == e.steps
    assert e.outside_lanes_m > 0  # it ran over the shoulder before the barrier
    assert e.reward == pytest.approx(-2.0 * e.lane_invasions - 30.0)


def test_highway_spawn_s_pins_the_start_and_rejects_a_place_off_the_route():
    env = make_env()()
    env.reset(seed=0, options={"route_id": "35", "spawn_s": 0.0})
    assert env.ego.s == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match=r"spawn_s must be a distance along the route in \[0, 2773\) m"):
        env.reset(options={"route_id": "35", "spawn_s": 5000.0})
    _, _, _, _, info = env.step(np.zeros(1, np.float32))
    assert info["collision_with"] is None and info["outside_lanes_m"] == 0.0
