"""CARLA leaderboard 1.0 route records and scores, computed from our evaluation episodes.

The record vocabulary is the leaderboard's (``route_id``, ``status``, ``infractions``, ``scores``,
``meta``), so anyone who reads CARLA results reads ours. The rules are the leaderboard 1.0 statistics
manager's:

* ``score_route``: the percentage of the route completed (0-100); exactly 100 for a completed route
  (the leaderboard's ``ROUTE_COMPLETED`` event sets it so).
* ``score_penalty``: the product of one factor per infraction: 0.50 per pedestrian collision, 0.60 per
  vehicle collision, 0.65 per layout (static) collision, and ``1 - p/100`` for driving ``p`` percent of
  the distance outside the route's lanes. (The leaderboard's red-light 0.70 and stop-sign 0.80 factors
  exist in the vocabulary but our simulators have neither, so their lists stay empty.)
* ``score_composed = max(score_route * score_penalty, 0)``.
* ``meta.route_length``: the route's length as the leaderboard knows it, the straight 3-D distances
  between consecutive waypoints of the route file summed (``compute_route_length``;
  :attr:`offenc_bench.suite.routes.Route.leaderboard_length`). ``meta.centerline_length`` (ours) is the curved
  centre line our envs drive and measure completion along, 1-13 % longer on the packaged routes.

The global record (:func:`global_record`) is the leaderboard 1.0's ``compute_global_statistics``:

* ``scores``: each score summed over the route records and divided by the number of routes;
  ``scores_std_dev``: the sample standard deviation over routes, ``sqrt(sum (x - mean)^2 / (n - 1))``,
  and the string ``"NaN"`` for every score when there is a single route.
* ``infractions``: per infraction kind, the sum over routes of that route's rate per km,
  ``count / max(score_route / 100 * route_length / 1000, 0.001)``: the route's infractions per km of route
  the leaderboard reckons it completed (not its odometer), with the leaderboard's floor of 0.001 km and no
  route skipped, so a collision of a car that never moved counts 1,000 per km, as in the leaderboard's own
  global record. A sum of per-route rates, not total count over total distance: with several routes it
  grows with their number.
* ``status``: ``"Completed"`` when every route is, else ``"Failed"``; ``meta.exceptions`` lists
  ``[route_id, index, status]`` of each route that did not complete; ``meta.total_length`` is the sum of
  the routes' ``route_length``. ``route_id`` and ``index`` are -1.

Differences from CARLA, stated so tables can say what they measured: our episodes end at the first
collision (CARLA drives on), so a collision also caps ``score_route``; a run out of steps is
``"Failed - Agent timed out"`` and a collision ``"Failed - Agent collided"``; ``lane_invasions`` (one
entry per marking crossed) is an extra list the leaderboard does not penalise, kept because it is the
paper's metric, and its global rate is computed like the others'. Our records have no
``duration_system`` / ``duration_game``, so the global ``meta`` has neither; it adds ``km_driven`` (the
odometer over all routes) and ``total_routes``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from offenc_bench.run.scoring.evaluation import EvaluationEpisode

#: Penalty factor per collision, by what was hit (leaderboard 1.0).
COLLISION_PENALTY = {"collisions_pedestrian": 0.50, "collisions_vehicle": 0.60, "collisions_layout": 0.65}

#: Infraction lists of a record, in the leaderboard's order (``lane_invasions`` is ours).
INFRACTION_KEYS = ("collisions_pedestrian", "collisions_vehicle", "collisions_layout", "red_light",
                   "stop_infraction", "outside_route_lanes", "route_dev", "route_timeout", "vehicle_blocked",
                   "lane_invasions")

#: The leaderboard's floor on a route's completed km in the global infraction rates.
KM_FLOOR = 0.001

#: Route completion at or above which a route counts as completed (the env stops just short of the end).
COMPLETED = 0.99

RULES = ("CARLA leaderboard 1.0: score_route = % of the route completed; score_penalty = 0.50 per "
         "pedestrian, 0.60 per vehicle, 0.65 per layout collision, x (1 - % driven outside route lanes / 100); "
         "score_composed = max(score_route x score_penalty, 0); our episodes end at a collision; global "
         "record: mean scores and their sample std dev over routes, infractions = sum over routes of count "
         "per km of route completed (max(score_route / 100 x route_length, 0.001 km))")

#: How :func:`global_record` aggregates the route records (leaderboard 1.0 ``compute_global_statistics``).
GLOBAL_RULES = ("CARLA leaderboard 1.0 global record: scores = mean over routes, scores_std_dev = sample "
                "std over routes (n - 1; 'NaN' for one route); infractions = sum over every route of "
                "count / max(score_route / 100 x route_length / 1000, 0.001) (per km of route completed, "
                "route_length = straight lines between the route file's waypoints), not total count / total km")

_COLLIDED_WITH = {"vehicle": "collisions_vehicle", "pedestrian": "collisions_pedestrian", "layout": "collisions_layout"}


def _collision_key(with_what: str | None) -> str:
    # An env that does not say what it hit reports a layout collision: the milder penalty, never inflated.
    return _COLLIDED_WITH.get(with_what or "layout", "collisions_layout")


def route_record(episode: EvaluationEpisode, index: int, route_length_m: float,
                 centerline_length_m: float | None = None) -> dict[str, Any]:
    """The leaderboard 1.0 route record of one evaluation episode (``index``: its place in the run).

    ``route_length_m`` becomes ``meta.route_length``: give the leaderboard's length of the route
    (:attr:`offenc_bench.suite.routes.Route.leaderboard_length`), which :func:`global_record` uses for the
    infraction rates. ``centerline_length_m``, where given, is kept as ``meta.centerline_length``.
    """
    infractions: dict[str, list[str]] = {key: [] for key in INFRACTION_KEYS}
    for event in episode.events:
        at = f"at step {event['step']}, {event['distance_m']:.1f} m driven"
        if event["kind"] == "collision":
            what = {"layout": "the barrier (layout)", "vehicle": "a vehicle", "pedestrian": "a pedestrian"}.get(
                event.get("with") or "", "an object")
            infractions[_collision_key(event.get("with"))].append(f"Agent collided against {what} {at}")
        else:
            for _ in range(int(event.get("count", 1))):
                infractions["lane_invasions"].append(f"Agent crossed a lane marking {at}")
    outside_percent = 0.0
    if episode.outside_lanes_m and episode.distance_m > 0:
        outside_percent = min(100.0, 100.0 * episode.outside_lanes_m / episode.distance_m)
        infractions["outside_route_lanes"].append(
            f"Agent went outside its route lanes for about {episode.outside_lanes_m:.1f} meters "
            f"({outside_percent:.2f}% of the completed route)")
    penalty = 1.0
    for key, factor in COLLISION_PENALTY.items():
        penalty *= factor ** len(infractions[key])
    penalty *= 1.0 - outside_percent / 100.0
    completion = min(max(episode.route_completion, 0.0), 1.0)
    if completion >= COMPLETED:
        status = "Completed"
    elif episode.terminated:
        status = "Failed - Agent collided"
    else:
        status = "Failed - Agent timed out"
        infractions["route_timeout"].append(f"Route timeout after {episode.steps} steps")
    score_route = 100.0 if status == "Completed" else 100.0 * completion
    return {
        "index": index,
        "route_id": f"RouteScenario_{episode.route_id}",
        "repetition": episode.repetition,
        "status": status,
        "infractions": infractions,
        "scores": {
            "score_route": round(score_route, 4),
            "score_penalty": round(penalty, 6),
            "score_composed": round(max(score_route * penalty, 0.0), 4),
        },
        "meta": {
            "route_length": round(route_length_m, 2),
            **({} if centerline_length_m is None else {"centerline_length": round(centerline_length_m, 2)}),
            "distance_m": round(episode.distance_m, 2),
            "steps": episode.steps,
            "reward": episode.reward,
        },
    }


def global_record(records: Sequence[dict[str, Any]], total_routes: int | None = None) -> dict[str, Any]:
    """The leaderboard 1.0 global record of a run's route records (module docstring for the rules).

    Our own implementation of ``StatisticsManager.compute_global_statistics`` in
    ``leaderboard/utils/statistics_manager.py`` of carla-simulator/leaderboard, branch ``leaderboard-1.0``
    (read at 2165f5e). ``total_routes`` is what the leaderboard divides by (routes x repetitions, which it
    knows in advance); by default the number of records. With no records the record is the leaderboard's
    empty one: scores and ``scores_std_dev`` 0, the infraction lists empty.
    """
    routes = len(records) if total_routes is None else int(total_routes)
    if routes < len(records):
        raise ValueError(f"total_routes is {routes} but there are {len(records)} route records")
    score_keys = ("score_route", "score_penalty", "score_composed")
    scores: dict[str, float] = {key: 0.0 for key in score_keys}
    std_dev: dict[str, Any] = {key: 0.0 for key in score_keys}
    infractions: dict[str, Any] = {key: [] for key in INFRACTION_KEYS}
    exceptions = [[r["route_id"], r["index"], r["status"]] for r in records if r["status"] != "Completed"]
    meta: dict[str, Any] = {"total_length": round(sum(r["meta"]["route_length"] for r in records), 2)}
    if records:
        infractions = {key: 0.0 for key in INFRACTION_KEYS}
        for record in records:
            # the leaderboard's floor, not a skip: a route never started still counts its infractions
            km = max(record["scores"]["score_route"] / 100.0 * record["meta"]["route_length"] / 1000.0, KM_FLOOR)
            for key in INFRACTION_KEYS:
                infractions[key] += len(record["infractions"].get(key, [])) / km
        scores = {key: sum(r["scores"][key] for r in records) / routes for key in score_keys}
        if routes == 1:
            std_dev = {key: "NaN" for key in score_keys}
        else:
            std_dev = {key: round(math.sqrt(sum((r["scores"][key] - scores[key]) ** 2 for r in records)
                                            / (routes - 1)), 4)
                       for key in score_keys}
        scores = {key: round(value, 4) for key, value in scores.items()}
        infractions = {key: round(value, 4) for key, value in infractions.items()}
    if exceptions:
        meta["exceptions"] = exceptions
    meta["total_routes"] = routes
    meta["km_driven"] = round(sum(r["meta"]["distance_m"] for r in records) / 1000.0, 3)
    return {"route_id": -1, "index": -1, "status": "Failed" if exceptions else "Completed",
            "infractions": infractions, "scores": scores, "scores_std_dev": std_dev, "meta": meta,
            "rules": GLOBAL_RULES}
