"""Vehicles of the ``bullet`` env: the ego's kinematic bicycle, lane-following traffic, IDM, collisions.

The motion models are the ``highway`` env's, written out in plain Python so the 3D env needs no
highway-env road: the ego is highway-env's kinematic bicycle (referenced at the car's centre, slip angle
``beta = atan(tan(steer) / 2)``), traffic moves exactly along its lane in Frenet coordinates ``(s, d)`` and
never changes lanes, and every car's speed follows highway-env's IDM (same constants) towards its
target speed, braking for the vehicle in its path. Who is in whose path is the ``highway`` env's
:func:`~offenc_bench_plugins.envs.highway.path_gaps` (same lane overlap on one pass of the route; a
crossing car at junctions), so the autopilot alone never rear-ends a stopped car in the ego's lane.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from offenc_bench.route_env.road import RoadLayout, RouteGeometry
from offenc_bench_plugins.envs.bullet.scene import CAR_LENGTH, CAR_WIDTH
from offenc_bench_plugins.envs.highway import path_gaps

# highway-env's IDMVehicle constants.
ACC_MAX = 6.0
COMFORT_ACC_MAX = 3.0
COMFORT_ACC_MIN = -5.0
DISTANCE_WANTED = 5.0 + CAR_LENGTH
TIME_WANTED = 1.5
DELTA = 4.0


class Car:
    """A vehicle: Frenet ``(s, d)``, world ``position`` and ``heading``, ``speed`` and its target.

    Attributes:
        kind: ``"ego"``, ``"traffic"`` (follows its lane) or ``"stopped"`` (stands still in its lane).
        colour: index into the appearance's car colours.
        leader, leader_gap: the vehicle in its path and the distance (m, along the path) to it.
    """

    LENGTH = CAR_LENGTH
    WIDTH = CAR_WIDTH

    def __init__(
        self,
        geometry: RouteGeometry,
        s: float,
        d: float,
        speed: float,
        kind: str = "traffic",
        colour: int = 0,
    ) -> None:
        self.geometry = geometry
        self.s, self.d = float(s), float(d)
        x, y, self.heading = geometry.pose(self.s, self.d)
        self.position = np.array([x, y])
        self.speed = self.target_speed = float(speed)
        self.kind, self.colour = kind, colour
        self.leader: Car | None = None
        self.leader_gap = math.inf

    def acceleration(self) -> float:
        """highway-env's IDM towards ``target_speed``, braking for ``leader`` at ``leader_gap``."""
        accel = COMFORT_ACC_MAX * (1 - (max(self.speed, 0.0) / _not_zero(self.target_speed)) ** DELTA)
        if self.leader is not None:
            lead = self.leader
            closing = self.speed - lead.speed * math.cos(lead.heading - self.heading)
            desired = DISTANCE_WANTED + self.speed * TIME_WANTED
            desired += self.speed * closing / (2 * math.sqrt(-COMFORT_ACC_MAX * COMFORT_ACC_MIN))
            accel -= COMFORT_ACC_MAX * (desired / _not_zero(self.leader_gap)) ** 2
        return min(max(accel, -ACC_MAX), ACC_MAX)

    def step(self, dt: float, accel: float) -> None:
        """Move along the lane with acceleration ``accel`` (traffic) or stand still (stopped)."""
        if self.kind == "stopped":
            self.speed = 0.0
            return
        speed = max(self.speed + accel * dt, 0.0)
        self.s += 0.5 * (self.speed + speed) * dt
        self.speed = speed
        x, y, self.heading = self.geometry.pose(self.s, self.d)
        self.position[0], self.position[1] = x, y

    def corners(self) -> np.ndarray:
        """The footprint's corners ``(4, 2)``."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        hl, hw = self.LENGTH / 2, self.WIDTH / 2
        x, y = self.position
        return np.array(
            [
                [x + a * hl * c - b * hw * s, y + a * hl * s + b * hw * c]
                for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1))
            ]
        )


class EgoCar(Car):
    """The agent's car: steered by the policy, IDM autopilot for the speed, Frenet state tracked locally.

    After every step ``s, d`` are the centre's Frenet coordinates, found by a local projection from the
    previous vertex (so crossings and revisited stretches never confuse it), and ``footprint_d`` is
    ``(min d, max d)`` over the footprint's corners.
    """

    def __init__(
        self,
        geometry: RouteGeometry,
        layout: RoadLayout,
        s: float,
        d: float,
        heading: float,
        speed: float,
        max_steer: float,
    ) -> None:
        super().__init__(geometry, s, d, speed, kind="ego")
        self.layout = layout
        self.heading = float(heading)
        self.max_steer = max_steer
        self.steering = 0.0
        self.vertex = geometry.vertex_at(s)
        self._track()

    def steer(self, command: float) -> None:
        """Set the steering command in [-1, 1] (positive turns left)."""
        self.steering = command * self.max_steer

    def step(self, dt: float, accel: float) -> None:
        beta = math.atan(0.5 * math.tan(self.steering))
        self.position[0] += self.speed * math.cos(self.heading + beta) * dt
        self.position[1] += self.speed * math.sin(self.heading + beta) * dt
        self.heading += self.speed * math.sin(beta) / (self.LENGTH / 2) * dt
        self.speed = max(self.speed + accel * dt, 0.0)  # braking stops the car; it never reverses
        self._track()

    def _track(self) -> None:
        points = np.vstack([self.position[None], self.corners()])
        along, lateral, self.vertex = self.geometry.project_near(points, self.vertex)
        self.s, self.d = float(along[0]), float(lateral[0])
        self.footprint_d = (float(lateral[1:].min()), float(lateral[1:].max()))


def update_leaders(cars: Sequence[Car]) -> np.ndarray:
    """Set every car's ``leader`` and ``leader_gap`` from :func:`path_gaps`; returns the gap matrix."""
    gaps = path_gaps(cars)
    nearest = gaps.argmin(axis=1)
    for car, row, j in zip(cars, gaps, nearest, strict=True):
        gap = float(row[j])
        car.leader, car.leader_gap = (cars[j], gap) if gap < math.inf else (None, math.inf)
    return gaps


def step_all(cars: Sequence[Car], dt: float) -> None:
    """One simulation step: find leaders, take every car's IDM acceleration, then move them all."""
    update_leaders(cars)
    accels = [car.acceleration() for car in cars]
    for car, accel in zip(cars, accels, strict=True):
        car.step(dt, accel)


def rectangles_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two convex quads ``(4, 2)``."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        axes = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        pa, pb = a @ axes.T, b @ axes.T
        if np.any((pa.max(axis=0) < pb.min(axis=0)) | (pb.max(axis=0) < pa.min(axis=0))):
            return False
    return True


def collides(ego: Car, cars: Sequence[Car]) -> bool:
    """True when the ego's footprint overlaps any other car's."""
    reach = math.hypot(Car.LENGTH, Car.WIDTH)
    mine = None
    for car in cars:
        if (
            car is ego
            or abs(car.position[0] - ego.position[0]) > reach
            or abs(car.position[1] - ego.position[1]) > reach
        ):
            continue
        mine = ego.corners() if mine is None else mine
        if rectangles_overlap(mine, car.corners()):
            return True
    return False


def _not_zero(x: float, eps: float = 1e-2) -> float:
    if abs(x) > eps:
        return x
    return eps if x >= 0 else -eps
