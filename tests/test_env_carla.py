"""The ``carla`` env without a CARLA server: options, routes and spawn poses in CARLA's frame, the speed
controller, the "package missing" and "no server" messages, and one episode against a fake client
module that behaves like ``carla`` 0.9.x (synchronous ticks, sensor callbacks on events)."""

from __future__ import annotations

import math
import socket
import sys
import types

import numpy as np
import pytest
from offenc_bench_plugins.envs import carla as carla_env
from offenc_bench_plugins.envs.carla import (
    MIN_GAP,
    CarlaDrivingEnv,
    CarlaNotInstalledError,
    CarlaUnavailableError,
    RouteProgress,
    SpeedController,
    bgra_to_rgb,
    claim_server,
    gap_ahead,
    map_name_matches,
    release_server,
    resolve_options,
    resolve_routes,
    spawn_transform,
)

from offenc_bench.contracts import STATE_GAP_CAP, STATE_KEYS, RewardCoefficients
from offenc_bench.suite.routes import load_routes, packaged_route_file

ROUTES = load_routes(packaged_route_file())

# -- a fake ``carla`` module: just enough of the 0.9.x client API, with the same names and semantics ------


class Vector3D:
    def __init__(self, x=0.0, y=0.0, z=0.0):
        self.x, self.y, self.z = x, y, z


class Location(Vector3D):
    def distance(self, other):
        return math.dist((self.x, self.y, self.z), (other.x, other.y, other.z))


class Rotation:
    def __init__(self, pitch=0.0, yaw=0.0, roll=0.0):
        self.pitch, self.yaw, self.roll = pitch, yaw, roll


class Transform:
    def __init__(self, location=None, rotation=None):
        self.location, self.rotation = location or Location(), rotation or Rotation()

    def get_forward_vector(self):
        yaw = math.radians(self.rotation.yaw)
        return Vector3D(math.cos(yaw), math.sin(yaw), 0.0)


class VehicleControl:
    def __init__(self, throttle=0.0, steer=0.0, brake=0.0):
        self.throttle, self.steer, self.brake = throttle, steer, brake


class WorldSettings:
    def __init__(self, synchronous_mode=False, fixed_delta_seconds=None):
        self.synchronous_mode, self.fixed_delta_seconds = synchronous_mode, fixed_delta_seconds


class Blueprint:
    def __init__(self, id):
        self.id, self.attributes = id, {"role_name": "autopilot", "number_of_wheels": "4"}

    def has_attribute(self, name):
        return name in self.attributes

    def get_attribute(self, name):
        return self.attributes[name]

    def set_attribute(self, name, value):
        self.attributes[name] = value


class Library(list):
    def filter(self, pattern):
        prefix = pattern.rstrip("*")
        key = lambda item: getattr(item, "type_id", None) or item.id  # noqa: E731  actors vs blueprints
        return Library(b for b in self if (key(b).startswith(prefix) if pattern.endswith("*") else key(b) == pattern))

    def find(self, id):
        return next(b for b in self if b.id == id)


class Actor:
    _ids = iter(range(100, 10**6))

    def __init__(self, world, blueprint, transform, parent=None):
        self.world, self.type_id, self.attributes = world, blueprint.id, dict(blueprint.attributes)
        self.id, self.transform, self.parent = next(Actor._ids), transform, parent
        self.velocity, self.control, self.callback = Vector3D(), VehicleControl(), None
        self.bounding_box = types.SimpleNamespace(extent=Vector3D(2.4, 1.0, 0.8))

    def get_transform(self):
        return self.transform

    def get_location(self):
        return self.transform.location

    def get_velocity(self):
        return self.velocity

    def set_target_velocity(self, v):
        self.velocity = v

    def apply_control(self, control):
        self.control = control

    def set_autopilot(self, enabled, port):
        self.autopilot = (enabled, port)

    def listen(self, callback):
        self.callback = callback

    def stop(self):
        self.callback = None


class Map:
    def __init__(self, name):
        self.name = name
        self.snap = None  # (dx, dy, z, yaw or None = keep the query's heading)

    def get_waypoint(self, location, project_to_road=True, lane_type=None):
        if self.snap is None:
            return None
        dx, dy, z, yaw = self.snap
        spot = Transform(Location(location.x + dx, location.y + dy, z), Rotation(yaw=yaw))
        return types.SimpleNamespace(transform=spot)

    def get_spawn_points(self):
        return []


class World:
    def __init__(self, server, town):
        self.server, self.map = server, Map(f"Carla/Maps/{town}")
        self.settings = WorldSettings()
        self.frame, self.actors = 0, []
        self.library = Library(Blueprint(i) for i in (
            "vehicle.tesla.model3", "vehicle.audi.tt", "sensor.camera.rgb", "sensor.other.lane_invasion",
            "sensor.other.collision"))
        self.pending: dict[int, list] = {}  # frame -> [(sensor type, event)]

    def get_settings(self):
        return WorldSettings(self.settings.synchronous_mode, self.settings.fixed_delta_seconds)

    def apply_settings(self, settings):
        self.settings = WorldSettings(settings.synchronous_mode, settings.fixed_delta_seconds)
        return self.frame

    def get_map(self):
        return self.map

    def get_blueprint_library(self):
        return self.library

    def try_spawn_actor(self, blueprint, transform, attach_to=None):
        actor = Actor(self, blueprint, transform, attach_to)
        self.actors.append(actor)
        return actor

    spawn_actor = try_spawn_actor

    def get_actors(self):
        return Library(a for a in self.actors)

    def tick(self, seconds=10.0):
        assert self.settings.synchronous_mode, "the env must tick a synchronous world"
        dt = self.settings.fixed_delta_seconds
        self.frame += 1
        for car in [a for a in self.actors if a.type_id.startswith("vehicle.")]:
            t = car.transform
            speed = math.hypot(car.velocity.x, car.velocity.y)
            speed = max(speed + (3.0 * car.control.throttle - 8.0 * car.control.brake) * dt, 0.0)
            t.rotation.yaw += 40.0 * car.control.steer * dt  # CARLA: positive steer turns right (yaw up)
            f = t.get_forward_vector()
            car.velocity = Vector3D(f.x * speed, f.y * speed, 0.0)
            t.location = Location(t.location.x + f.x * speed * dt, t.location.y + f.y * speed * dt, t.location.z)
        for sensor in [a for a in self.actors if a.callback is not None]:
            if sensor.type_id == "sensor.camera.rgb":
                w, h = int(sensor.attributes["image_size_x"]), int(sensor.attributes["image_size_y"])
                raw = np.zeros((h, w, 4), np.uint8)
                raw[..., 0], raw[..., 2], raw[..., 3] = 200, 10, 255  # blue in BGRA
                sensor.callback(types.SimpleNamespace(frame=self.frame, width=w, height=h, raw_data=raw.tobytes()))
            for kind, event in self.pending.get(self.frame, []):
                if sensor.type_id == kind:
                    sensor.callback(types.SimpleNamespace(frame=self.frame, **event))
        return self.frame


class TrafficManager:
    def __init__(self):
        self.sync, self.seed = False, None

    def set_synchronous_mode(self, mode=True):
        self.sync = mode

    def set_random_device_seed(self, seed):
        self.seed = seed


class Server:
    """What one fake CARLA server holds: its world and Traffic Managers."""

    def __init__(self, town="Town01"):
        self.world, self.loads, self.tms = None, [], {}
        self.world = World(self, town)


def fake_carla(server: Server | None) -> types.ModuleType:
    """A module with the client API; ``server=None`` behaves like the real client with nothing listening."""

    class Client:
        def __init__(self, host, port, worker_threads=0):
            self.endpoint, self.timeout = f"{host}:{port}", 5.0

        def set_timeout(self, seconds):
            self.timeout = seconds

        def get_world(self):
            if server is None:
                raise RuntimeError(f"time-out of {int(self.timeout * 1000)}ms while waiting for the simulator, "
                                   f"make sure the simulator is ready and connected to {self.endpoint}")
            return server.world

        def get_available_maps(self):
            return [f"/Game/Carla/Maps/Town0{i}" for i in (1, 2, 3, 4, 5, 6)]

        def load_world(self, town, reset_settings=True):
            server.loads.append((town, self.timeout))
            server.world = World(server, town)
            return server.world

        def get_trafficmanager(self, port=8000):
            return server.tms.setdefault(port, TrafficManager())

        def apply_batch_sync(self, commands, do_tick=False):
            ids = {c.actor_id for c in commands}
            server.world.actors = [a for a in server.world.actors if a.id not in ids]
            return []

    module = types.ModuleType("carla")
    module.Client, module.Location, module.Rotation, module.Transform = Client, Location, Rotation, Transform
    module.Vector3D, module.VehicleControl, module.WorldSettings = Vector3D, VehicleControl, WorldSettings
    module.LaneType = types.SimpleNamespace(Driving=2)
    module.command = types.SimpleNamespace(DestroyActor=lambda actor_id: types.SimpleNamespace(actor_id=actor_id))
    return module


@pytest.fixture
def server(monkeypatch):
    server = Server()
    monkeypatch.setitem(sys.modules, "carla", fake_carla(server))
    return server


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# -- options -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"prot": 2000}, "unknown carla option 'prot'; did you mean 'port'?"),
        ({"port": 70000}, "carla option 'port' must be an integer in [1, 65532], got 70000"),
        ({"port": 2000.5}, "carla option 'port' must be an integer"),
        ({"timeout": 0}, "carla option 'timeout' must be a number in [0.1, 300], got 0"),
        ({"image_size": 8}, "carla option 'image_size' must be an integer in [16, 1024], got 8"),
        ({"image_size": True}, "carla option 'image_size' must be an integer"),
        ({"fov": 180}, "carla option 'fov' must be a number in [10, 170], got 180"),
        ({"speed": 0.5}, "carla option 'speed' must be a number in [1, 30]"),
        ({"dt": 1.0}, "carla option 'dt' must be a number in [0.01, 0.5]"),
        ({"traffic": -1}, "carla option 'traffic' must be an integer in [0, 300]"),
        ({"servers": 0}, "carla option 'servers' must be an integer in [1, 64]"),
        ({"host": "my host"}, "carla option 'host' must be a host name or IP address"),
        ({"host": 2000}, "carla option 'host' must be a string, got 2000"),
        ({"vehicle": "tesla"}, "carla option 'vehicle' must be a CARLA vehicle blueprint id"),
    ],
)
def test_bad_options_name_the_option_and_the_range(options, message):
    with pytest.raises(ValueError) as err:
        resolve_options(options)
    assert message in str(err.value)


def test_defaults_are_filled_in():
    values = resolve_options({"image_size": 96})
    assert values["image_size"] == 96 and values["host"] == "localhost" and values["port"] == 2000
    assert values["timeout"] == 10.0 and values["fov"] == 90.0 and values["vehicle"] == "vehicle.tesla.model3"


def test_options_are_checked_before_the_package_is_needed(monkeypatch):
    monkeypatch.setitem(sys.modules, "carla", None)  # importing it raises ImportError
    with pytest.raises(ValueError, match="carla option 'fov' must be"):
        CarlaDrivingEnv(fov=1)


# -- package missing, no server --------------------------------------------------------------------------


def test_missing_package_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "carla", None)
    with pytest.raises(CarlaNotInstalledError) as err:
        CarlaDrivingEnv()
    assert "pip install 'offenc-bench[carla]'" in str(err.value) and "env 'highway'" in str(err.value)
    assert isinstance(err.value, ValueError)  # suite checks report it as an env problem


def test_no_server_message_with_a_client_that_times_out(monkeypatch):
    monkeypatch.setitem(sys.modules, "carla", fake_carla(None))
    with pytest.raises(CarlaUnavailableError) as err:
        CarlaDrivingEnv(host="127.0.0.1", port=2990, timeout=0.2)
    text = str(err.value)
    assert text.startswith("no CARLA server answered at 127.0.0.1:2990 within 0.2 s")
    assert "./CarlaUE4.sh -RenderOffScreen -carla-port=2990" in text and "CARLA 0.9.x" in text
    assert isinstance(err.value, ConnectionError) and isinstance(err.value, ValueError)
    # the failed env gave its server back: the next one may try the same port
    assert claim_server("127.0.0.1", 2990, 1) == 2990
    release_server("127.0.0.1", 2990)


def test_no_server_message_with_the_real_client_on_a_closed_port():
    pytest.importorskip("carla")
    port = _closed_port()
    with pytest.raises(CarlaUnavailableError, match=f"no CARLA server answered at 127.0.0.1:{port} within 0.3 s"):
        CarlaDrivingEnv(host="127.0.0.1", port=port, timeout=0.3)


def test_a_suite_on_carla_without_the_package_fails_validation_with_exit_2(tmp_path, monkeypatch, capsys):
    from offenc_bench.cli import main

    monkeypatch.setitem(sys.modules, "carla", None)
    suite = tmp_path / "carla.yaml"
    suite.write_text(
        'suite: c\nroutes: {file: routes_training.xml, ids: ["31"]}\nenv: {name: carla, options: {port: 2000}}\n'
        "episode: {max_steps: 10}\nencoders: [{name: random, options: {width: 8}}]\nheads: [avg1d_s]\n"
        "algorithm: {name: ppo}\nseeds: [0]\nnum_envs: 1\nbudget: {episodes: 1}\n"
    )
    assert main(["validate", str(suite)]) == 2
    err = capsys.readouterr().err
    assert "carla.yaml:3: env.options: env 'carla' needs the CARLA client package" in err
    from offenc_bench.plugins import get_registry
    from offenc_bench.run.preflight import check_suite
    from offenc_bench.suite.errors import SuiteError
    from offenc_bench.suite.load import load_suite

    registry = get_registry()
    with pytest.raises(SuiteError, match=r"carla\.yaml:3: env\.options: .*pip install 'offenc-bench\[carla\]'"):
        check_suite(load_suite(suite, [], registry), registry)


# -- routes, towns, spawn poses ----------------------------------------------------------------------------


def test_route_loading_defaults_and_errors():
    routes = resolve_routes(None, None, None)
    assert [r.route_id for r in routes] == ["31", "35", "46"]
    assert [r.town for r in routes] == ["Town04", "Town04", "Town06"]
    with pytest.raises(ValueError, match=r"routes_training\.xml: route ids \['999'\] not in the file"):
        resolve_routes(None, "routes_training.xml", ["999"])
    with pytest.raises(ValueError, match="not found"):
        resolve_routes(None, "nope.xml", None)
    with pytest.raises(ValueError, match="either routes or route_file"):
        resolve_routes([ROUTES["0"]], "routes_training.xml", None)


def test_town_names_match_server_map_names():
    assert map_name_matches("Carla/Maps/Town04", "Town04")
    assert map_name_matches("/Game/Carla/Maps/Town04/", "Town04")
    assert not map_name_matches("Carla/Maps/Town04_Opt", "Town04") and not map_name_matches("Town10HD", "Town01")


def test_spawn_transform_is_in_carla_frame_and_snaps_to_the_lane():
    carla = fake_carla(None)
    route = ROUTES["31"]
    world_map = Map("Carla/Maps/Town04")
    x0, y0, yaw0 = route.carla_waypoints[0]  # the file's own first waypoint
    t = spawn_transform(carla, world_map, route, 0.0)  # no lane found: the route's own pose, lifted
    assert (t.location.x, t.location.y, t.location.z) == pytest.approx((x0, y0, 0.5), abs=1e-6)
    assert math.remainder(t.rotation.yaw - yaw0, 360) == pytest.approx(0, abs=6)
    world_map.snap = (0.8, -0.6, 1.7, yaw0 + 3.0)  # a lane centre 1 m away, on a bridge, same way
    t = spawn_transform(carla, world_map, route, 0.0)
    assert (t.location.x, t.location.y, t.location.z) == pytest.approx((x0 + 0.8, y0 - 0.6, 2.2), abs=1e-6)
    assert t.rotation.yaw == pytest.approx(yaw0 + 3.0)
    world_map.snap = (0.8, -0.6, 1.7, yaw0 + 180.0)  # the opposite lane: not ours, keep the route pose
    t = spawn_transform(carla, world_map, route, 0.0)
    assert (t.location.x, t.location.y) == pytest.approx((x0, y0), abs=1e-6)
    world_map.snap = (6.0, 0.0, 1.7, yaw0)  # a lane too far away
    assert spawn_transform(carla, world_map, route, 0.0).location.x == pytest.approx(x0)


def test_route_progress_follows_the_route_in_carla_coordinates():
    route = ROUTES["31"]
    progress = RouteProgress(route, 0.0)
    distances = [progress.update(*route.carla_pose_at(s)[:2]) for s in np.arange(0.0, 300.0, 5.0)]
    assert np.all(np.diff(distances) > 0) and distances[-1] == pytest.approx(295.0, abs=1.5)


# -- helpers -----------------------------------------------------------------------------------------------


def test_speed_controller_accelerates_holds_and_brakes():
    controller = SpeedController(target=8.0, dt=0.1)
    throttle, brake = controller(2.0)
    assert throttle > 0.5 and brake == 0.0
    assert controller(12.0)[1] > 0.0 and controller(12.0)[0] == 0.0
    assert controller.set_point(math.inf) == 8.0
    assert controller.set_point(MIN_GAP + 2.0) == pytest.approx(math.sqrt(2 * 3.5 * 2.0))
    assert controller(8.0, gap=MIN_GAP - 0.5) == (0.0, 1.0)
    # a car ahead at 6 m while driving 8 m/s: brake, do not accelerate
    throttle, brake = controller(8.0, gap=6.0)
    assert throttle == 0.0 and brake > 0.5
    # closed loop on a point mass: settles at the target
    controller.reset()
    speed = 0.0
    for _ in range(400):
        throttle, brake = controller(speed)
        speed = max(speed + (3.0 * throttle - 8.0 * brake) * 0.1, 0.0)
    assert speed == pytest.approx(8.0, abs=0.3)


def test_gap_ahead_sees_only_vehicles_in_the_path():
    ego = (0.0, 0.0, 90.0, 2.4, 1.0)  # heading +y (CARLA yaw 90)
    assert gap_ahead(ego, np.array([[0.0, 20.0, 2.4, 1.0]])) == pytest.approx(20.0 - 4.8)
    assert gap_ahead(ego, np.array([[0.0, -20.0, 2.4, 1.0]])) == math.inf  # behind
    assert gap_ahead(ego, np.array([[3.5, 20.0, 2.4, 1.0]])) == math.inf  # next lane
    assert gap_ahead(ego, np.array([[0.0, 80.0, 2.4, 1.0]])) == math.inf  # beyond the look-ahead
    assert gap_ahead(ego, np.empty((0, 4))) == math.inf
    both = np.array([[0.0, 30.0, 2.4, 1.0], [0.5, 12.0, 2.0, 1.0]])
    assert gap_ahead(ego, both) == pytest.approx(12.0 - 4.4)


def test_bgra_to_rgb():
    raw = np.array([[[1, 2, 3, 255], [4, 5, 6, 255]]], np.uint8)
    rgb = bgra_to_rgb(raw.tobytes(), 2, 1)
    assert rgb.shape == (1, 2, 3) and rgb.dtype == np.uint8 and rgb[0, 0].tolist() == [3, 2, 1]
    with pytest.raises(ValueError, match="expected 3x1x4"):
        bgra_to_rgb(raw.tobytes(), 3, 1)


def test_servers_are_claimed_one_per_env():
    assert claim_server("h", 4000, 2) == 4000
    assert claim_server("h", 4000, 2) == 4003
    with pytest.raises(CarlaUnavailableError, match="already driven by another 'carla' env.*-carla-port=4006"):
        claim_server("h", 4000, 2)
    release_server("h", 4000)
    assert claim_server("h", 4000, 2) == 4000
    release_server("h", 4000)
    release_server("h", 4003)


# -- one episode on the fake client ------------------------------------------------------------------------


def test_an_episode_on_a_fake_server(server):
    env = CarlaDrivingEnv(route_ids=["31"], max_steps=5, image_size=32, fov=100, dt=0.05, port=2100,
                          reward=RewardCoefficients(lane_invasion=-2.0, collision=-30.0), render_mode="rgb_array")
    assert env.observation_space.shape == (32, 32, 3)
    obs, info = env.reset(seed=3)
    world = server.world
    assert server.loads and server.loads[0][0] == "Town04"  # the route's town, loaded with the long timeout
    assert server.loads[0][1] == 120.0
    assert world.settings.synchronous_mode and world.settings.fixed_delta_seconds == 0.05
    assert server.tms[8000].sync
    assert obs.shape == (32, 32, 3) and obs.dtype == np.uint8 and obs[0, 0].tolist() == [10, 0, 200]
    state = info.pop("driving_state")
    assert info == {"lane_invasion": 0, "collision": 0, "route_id": "31", "route_completion": 0.0,
                    "distance_m": 0.0, "speed": pytest.approx(8.0)}
    # spawned on the route's centre line, along it, nobody ahead (the gap's cap), at the target speed
    assert isinstance(state, tuple) and len(state) == len(STATE_KEYS)
    assert abs(state[0]) < 0.5 and abs(state[1]) < 0.2 and state[3] == STATE_GAP_CAP and state[4] == pytest.approx(8.0)
    ego = env.ego
    assert ego.attributes["role_name"] == "hero" and ego.type_id == "vehicle.tesla.model3"
    camera = next(a for a in world.actors if a.type_id == "sensor.camera.rgb")
    assert camera.parent is ego and camera.attributes["fov"] == "100.0"
    assert {a.type_id for a in world.actors if a.parent is ego} == {
        "sensor.camera.rgb", "sensor.other.lane_invasion", "sensor.other.collision"}
    # the spawn pose lies on the route, in CARLA's frame
    route = env.route
    x, y = ego.get_location().x, ego.get_location().y
    line = route.centerline
    nearest = int(np.argmin(np.hypot(line[:, 0] - x, line[:, 1] + y)))  # the centre line mirrored to CARLA's y
    px, py, pyaw = route.carla_pose_at(route.arc_length[nearest])
    assert math.hypot(px - x, py - y) < 1.0
    assert abs(math.remainder(ego.get_transform().rotation.yaw - pyaw, 360)) < 10

    # steering +1 (left, our convention) is CARLA steer -max_steer (left); lane markings count per step
    world.pending[world.frame + 1] = [("sensor.other.lane_invasion", {"crossed_lane_markings": ["a", "b"]})]
    obs, reward, terminated, truncated, info = env.step(np.array([1.0], np.float32))
    assert info["driving_state"][1] > state[1]  # steering left turns the heading error positive (left)
    assert ego.control.steer == pytest.approx(-1.0)
    assert info["lane_invasion"] == 2 and reward == -4.0 and not terminated and not truncated
    assert info["distance_m"] > 0.3 and info["route_completion"] > 0
    yaw_before = ego.get_transform().rotation.yaw
    obs, reward, terminated, truncated, info = env.step([0.0])
    assert info["lane_invasion"] == 0 and reward == 0.0 and ego.get_transform().rotation.yaw == yaw_before
    world.pending[world.frame + 1] = [("sensor.other.collision", {"other_actor": None})]
    obs, reward, terminated, truncated, info = env.step([0.0])
    assert info["collision"] == 1 and reward == -30.0 and terminated and not truncated
    assert env.render().shape == (32, 32, 3)

    # a new episode replaces the actors; truncation after max_steps
    env.reset(seed=4)
    assert len([a for a in server.world.actors if a.type_id.startswith("vehicle.")]) == 1
    for i in range(5):
        *_, truncated, info = env.step([0.0])
    assert truncated and info["collision"] == 0

    env.close()
    assert server.world.actors == []
    assert not server.world.settings.synchronous_mode and not server.tms[8000].sync
    # the server is free again for the next env of this process
    assert claim_server("localhost", 2100, 1) == 2100
    release_server("localhost", 2100)


def test_two_envs_in_one_process_take_two_servers(server):
    first = CarlaDrivingEnv(route_ids=["31"], port=2200, servers=2)
    second = CarlaDrivingEnv(route_ids=["31"], port=2200, servers=2)
    assert (first.port, second.port) == (2200, 2203) and (first.tm_port, second.tm_port) == (8000, 8001)
    with pytest.raises(CarlaUnavailableError, match="one server per env"):
        CarlaDrivingEnv(route_ids=["31"], port=2200, servers=2)
    first.close()
    second.close()


def test_a_town_the_server_lacks_is_named(server):
    env = CarlaDrivingEnv(routes=[ROUTES["0"]], port=2300)
    route = type(ROUTES["0"])("x", "Town99", ROUTES["0"].waypoints, "mine.xml")
    env.routes = [route]
    with pytest.raises(ValueError, match="town 'Town99', which the CARLA server at localhost:2300 does not have"):
        env.reset(seed=0)
    env.close()


def test_plugin_registers_without_the_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "carla", None)
    registered = []
    carla_env.register_envs(registered.append)
    assert registered[0].name == "carla" and "offenc-bench[carla]" in registered[0].description
