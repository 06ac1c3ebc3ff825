"""CARLA leaderboard 1.0 records and scores against hand-computed values."""

from __future__ import annotations

import math

import pytest

from offenc_bench.run.scoring.carla_scores import global_record, route_record
from offenc_bench.run.scoring.evaluation import EvaluationEpisode
from offenc_bench.suite.routes import load_routes, select_routes


def episode(completion=0.5, terminated=False, events=(), distance=500.0, outside=None, steps=400, route="31"):
    return EvaluationEpisode(route_id=route, repetition=0, steps=steps, reward=-2.0 * len(events),
                             terminated=terminated, route_completion=completion, distance_m=distance,
                             outside_lanes_m=outside, events=list(events))


def collision(with_what, step=10):
    return {"kind": "collision", "with": with_what, "step": step, "distance_m": 8.0, "route_completion": 0.01}


def test_a_clean_timed_out_drive_scores_its_completion():
    record = route_record(episode(completion=0.25), index=3, route_length_m=2000.0)
    assert record["route_id"] == "RouteScenario_31" and record["index"] == 3
    assert record["status"] == "Failed - Agent timed out"
    assert record["scores"] == {"score_route": 25.0, "score_penalty": 1.0, "score_composed": 25.0}
    assert len(record["infractions"]["route_timeout"]) == 1


def test_a_completed_route_is_completed():
    record = route_record(episode(completion=0.995), 0, 2000.0)
    assert record["status"] == "Completed" and record["infractions"]["route_timeout"] == []
    assert record["scores"]["score_route"] == 100.0  # exactly, as the leaderboard's ROUTE_COMPLETED sets it


@pytest.mark.parametrize(("hit", "key", "factor"), [
    ("vehicle", "collisions_vehicle", 0.60), ("layout", "collisions_layout", 0.65),
    ("pedestrian", "collisions_pedestrian", 0.50), (None, "collisions_layout", 0.65),
])
def test_each_collision_class_has_the_leaderboard_penalty(hit, key, factor):
    record = route_record(episode(completion=0.4, terminated=True, events=[collision(hit)]), 0, 1000.0)
    assert record["status"] == "Failed - Agent collided"
    assert len(record["infractions"][key]) == 1
    assert record["scores"]["score_penalty"] == pytest.approx(factor)
    assert record["scores"]["score_composed"] == pytest.approx(40.0 * factor)


def test_outside_lanes_and_lane_invasions():
    # 50 m of 400 m outside the lanes: factor 1 - 12.5/100; lane invasions are listed, not penalised
    events = [{"kind": "lane_invasion", "count": 2, "step": 5, "distance_m": 4.0, "route_completion": 0.0}]
    record = route_record(episode(completion=0.2, events=events, distance=400.0, outside=50.0), 0, 2000.0)
    assert record["scores"]["score_penalty"] == pytest.approx(0.875)
    assert record["scores"]["score_composed"] == pytest.approx(20.0 * 0.875)
    assert len(record["infractions"]["lane_invasions"]) == 2
    assert "12.50% of the completed route" in record["infractions"]["outside_route_lanes"][0]


def test_penalties_multiply_and_composed_is_route_times_penalty():
    events = [collision("vehicle"), collision("layout", step=20)]
    record = route_record(episode(completion=0.5, terminated=True, events=events, distance=100.0, outside=10.0),
                          0, 1000.0)
    assert record["scores"]["score_penalty"] == pytest.approx(0.60 * 0.65 * 0.90)
    assert record["scores"]["score_composed"] == pytest.approx(50.0 * 0.60 * 0.65 * 0.90, abs=1e-3)


def leaderboard_global_infractions(records):
    """The leaderboard 1.0 formula (statistics_manager.compute_global_statistics), written out: per kind,
    the sum over every route of count / max(score_route / 100 * route_length / 1000, 0.001)."""
    totals = {}
    for record in records:
        for key, entries in record["infractions"].items():
            totals.setdefault(key, 0.0)
            km = max(record["scores"]["score_route"] / 100 * record["meta"]["route_length"] / 1000, 0.001)
            totals[key] += len(entries) / km
    return totals


def three_routes():
    lanes = [{"kind": "lane_invasion", "count": 3, "step": 5, "distance_m": 4.0, "route_completion": 0.0}]
    return [
        # 50 % of 2000 m = 1.0 km: 1 vehicle collision, 3 lane invasions; score 50 x 0.60 = 30
        route_record(episode(completion=0.5, terminated=True, events=[collision("vehicle"), *lanes],
                             distance=900.0, route="1"), 0, 2000.0),
        # 80 % of 500 m = 0.4 km: timed out, 10 % outside the lanes, 2 lane invasions; score 80 x 0.90 = 72
        route_record(episode(completion=0.8, events=[{**lanes[0], "count": 2}], distance=400.0, outside=40.0,
                             route="2"), 1, 500.0),
        # never moved (score_route 0): its pedestrian collision counts over the 0.001 km floor; score 0
        route_record(episode(completion=0.0, terminated=True, events=[collision("pedestrian")], distance=0.0,
                             route="3"), 2, 1000.0),
    ]


def test_global_record_is_the_leaderboards_compute_global_statistics():
    records = three_routes()
    summary = global_record(records)
    rates = summary["infractions"]
    assert rates == pytest.approx(leaderboard_global_infractions(records))
    # by hand: vehicle 1 / 1.0 km; outside lanes and timeout 1 / 0.4 km each; lane invasions 3/1.0 + 2/0.4;
    # the pedestrian collision of the route that never moved: 1 / 0.001 km (total count / odometer would
    # give 1 / 1.3 km)
    assert rates["collisions_vehicle"] == pytest.approx(1.0)
    assert rates["outside_route_lanes"] == pytest.approx(2.5)
    assert rates["route_timeout"] == pytest.approx(2.5)
    assert rates["lane_invasions"] == pytest.approx(8.0)
    assert rates["collisions_pedestrian"] == pytest.approx(1000.0) and rates["collisions_layout"] == 0.0
    # scores: means over the 3 routes; scores_std_dev: sample standard deviations (n - 1)
    assert summary["scores"] == pytest.approx(
        {"score_route": 130.0 / 3, "score_penalty": 2.0 / 3, "score_composed": 34.0}, abs=1e-4)
    assert summary["scores_std_dev"] == pytest.approx(
        {"score_route": 40.414519, "score_penalty": 0.208167, "score_composed": 36.166283}, abs=1e-4)
    assert summary["route_id"] == -1 and summary["index"] == -1 and summary["status"] == "Failed"
    assert summary["meta"]["total_length"] == pytest.approx(3500.0)
    assert summary["meta"]["total_routes"] == 3 and summary["meta"]["km_driven"] == pytest.approx(1.3)
    assert summary["meta"]["exceptions"] == [
        ["RouteScenario_1", 0, "Failed - Agent collided"], ["RouteScenario_2", 1, "Failed - Agent timed out"],
        ["RouteScenario_3", 2, "Failed - Agent collided"]]


def test_global_rates_are_a_sum_of_route_rates_not_a_ratio_of_totals():
    # two identical routes, 1 collision per 0.5 km each: the leaderboard reports 4 per km, not 2
    records = [route_record(episode(completion=0.5, terminated=True, events=[collision("layout")]), i, 1000.0)
               for i in range(2)]
    assert global_record(records)["infractions"]["collisions_layout"] == pytest.approx(4.0)


def test_one_route_has_nan_std_dev_and_total_routes_divides_the_means():
    record = route_record(episode(completion=0.995), 0, 2000.0)
    summary = global_record([record])
    assert summary["status"] == "Completed" and "exceptions" not in summary["meta"]
    assert summary["scores_std_dev"] == dict.fromkeys(("score_route", "score_penalty", "score_composed"), "NaN")
    # the leaderboard divides by the routes it was asked to drive: a missing one counts as 0
    halved = global_record([record], total_routes=2)
    assert halved["scores"]["score_route"] == pytest.approx(100.0 / 2)
    assert halved["scores_std_dev"]["score_route"] == pytest.approx(math.sqrt((100.0 - 50.0) ** 2 / 1))
    with pytest.raises(ValueError, match="total_routes"):
        global_record([record, record], total_routes=1)


def test_the_leaderboards_rules_at_their_edges():
    """Worked out from the official rule, max(score_route / 100 * route_length / 1000, 0.001) km per route
    and no route skipped: a route never started, a half-done 1 km route, a sub-metre route."""
    still = route_record(episode(completion=0.0, terminated=True, events=[collision("vehicle")]), 0, 1000.0)
    half = route_record(episode(completion=0.5, terminated=True, events=[collision("vehicle")]), 1, 1000.0)
    # 1 / 0.001 km + 1 / 0.5 km (the project used to skip the first route and give 2.0)
    assert global_record([still, half])["infractions"]["collisions_vehicle"] == pytest.approx(1002.0)
    # a 0.4 m route driven to its end with a collision: 0.0004 km completed, floored at 0.001 km
    tiny = route_record(episode(completion=1.0, events=[collision("layout")], distance=0.4), 0, 0.4)
    assert tiny["scores"]["score_route"] == 100.0
    assert global_record([tiny])["infractions"]["collisions_layout"] == pytest.approx(1000.0)
    # two routes never started: each collision counts 1,000 per km, not 0
    assert global_record([still, still])["infractions"]["collisions_vehicle"] == pytest.approx(2000.0)


def test_no_route_moved_without_infractions_gives_zero_rates_and_no_records_the_empty_record():
    still = route_record(episode(completion=0.0, terminated=True, events=[]), 0, 1000.0)
    assert set(global_record([still, still])["infractions"].values()) == {0.0}
    empty = global_record([])
    assert empty["scores"] == {"score_route": 0.0, "score_penalty": 0.0, "score_composed": 0.0}
    assert empty["scores_std_dev"] == empty["scores"] and empty["infractions"]["collisions_vehicle"] == []


def test_route_length_is_the_leaderboards_and_the_centre_line_is_kept(tmp_path):
    path = tmp_path / "r.xml"
    path.write_text('<routes><route id="7" town="T">'
                    '<waypoint x="0" y="0" z="0" yaw="0"/><waypoint x="3" y="4" z="12" yaw="90"/>'
                    '<waypoint x="3" y="10" yaw="90"/></route></routes>')
    route = load_routes(path)["7"]
    # 3-4-12 up, then 6 across and 12 down
    assert route.leaderboard_length == pytest.approx(13.0 + math.sqrt(36 + 144))
    record = route_record(episode(), 0, route.leaderboard_length, route.length)
    assert record["meta"]["route_length"] == pytest.approx(route.leaderboard_length, abs=0.01)
    assert record["meta"]["centerline_length"] == pytest.approx(route.length, abs=0.01)
    # a packaged route: the straight lines between its 11 waypoints are shorter than the curved centre line
    town01 = select_routes("routes_training.xml", ["0"])[0]
    assert town01.leaderboard_length == pytest.approx(737.42, abs=0.01) and town01.length > 745.0


def test_infractions_are_written_as_the_leaderboard_writes_them():
    """The texts of each infraction list, word for word (what a CARLA results parser reads)."""
    lane = {"kind": "lane_invasion", "count": 2, "step": 4, "distance_m": 3.25, "route_completion": 0.0}
    events = [collision("vehicle", step=7), collision("layout", step=9), collision(None, step=11), lane]
    record = route_record(episode(events=events, terminated=True, outside=2.0, distance=40.0, completion=0.02),
                          index=0, route_length_m=1000.0)
    infractions = record["infractions"]
    assert infractions["collisions_vehicle"] == ["Agent collided against a vehicle at step 7, 8.0 m driven"]
    assert infractions["collisions_layout"] == [
        "Agent collided against the barrier (layout) at step 9, 8.0 m driven",
        "Agent collided against an object at step 11, 8.0 m driven",
    ]
    assert infractions["lane_invasions"] == ["Agent crossed a lane marking at step 4, 3.2 m driven"] * 2
    assert infractions["outside_route_lanes"] == [
        "Agent went outside its route lanes for about 2.0 meters (5.00% of the completed route)"]
    assert record["status"] == "Failed - Agent collided" and infractions["route_timeout"] == []
    # penalties: vehicle 0.60, layout 0.65 twice, outside lanes 5%
    assert record["scores"]["score_penalty"] == pytest.approx(0.60 * 0.65 * 0.65 * 0.95, abs=1e-6)
    assert record["meta"] == {"route_length": 1000.0, "distance_m": 40.0, "steps": 400, "reward": -8.0}
