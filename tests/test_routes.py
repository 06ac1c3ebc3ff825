"""CARLA route files: parsing, error messages, and the centre line through the waypoints."""

import math

import numpy as np
import pytest

from offenc_bench.suite.routes import RouteFileError, hermite_centerline, load_routes, packaged_route_file


def test_packaged_training_routes_parse():
    routes = load_routes(packaged_route_file())
    assert len(routes) == 50 and list(routes)[:3] == ["0", "1", "2"]
    assert routes["31"].town == "Town04" and routes["46"].town == "Town06"
    assert len(load_routes(packaged_route_file("routes_devtest.xml"))) == 4


def test_centerline_passes_through_every_waypoint_along_its_yaw():
    route = load_routes(packaged_route_file())["31"]
    line = route.centerline
    for x, y, yaw in route.waypoints:
        i = np.argmin(np.hypot(line[:, 0] - x, line[:, 1] - y))
        assert math.hypot(line[i, 0] - x, line[i, 1] - y) < 1e-6
        assert abs(math.remainder(line[i, 2] - yaw, 2 * math.pi)) < 0.1
    steps = np.hypot(*np.diff(line[:, :2], axis=0).T)
    assert steps.max() < 1.5 and route.length == pytest.approx(steps.sum())


def test_quarter_turn_follows_a_circular_arc():
    # two waypoints on a radius-20 circle, a quarter turn apart: the curve should stay on that circle
    line = hermite_centerline(np.array([[20.0, 0.0, math.pi / 2], [0.0, 20.0, math.pi]]), spacing=0.5)
    radius = np.hypot(line[:, 0], line[:, 1])
    assert np.abs(radius - 20.0).max() < 0.1


def test_yaw_is_mirrored_into_a_right_handed_frame(tmp_path):
    path = tmp_path / "r.xml"
    path.write_text('<routes><route id="7" town="T"><waypoint x="0" y="0" yaw="90"/>'
                    '<waypoint x="0" y="10" yaw="90"/></route></routes>')
    route = load_routes(path)["7"]
    # CARLA's +y (and +90 deg yaw) is to the right of +x; we mirror both, so the road heads to -y
    assert route.waypoints[1, 1] == -10.0 and route.waypoints[0, 2] == pytest.approx(-math.pi / 2)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("not xml at all <", "not valid XML"),
        ("<other/>", "not a CARLA route file"),
        ('<routes><route id="1"><waypoint x="0" y="0" yaw="0"/></route></routes>', "at least two"),
        ('<routes><route id="1"><waypoint x="0" y="0"/><waypoint x="1" y="0"/></route></routes>', "numeric x, y"),
    ],
)
def test_bad_route_files_name_the_file_and_the_problem(tmp_path, text, message):
    path = tmp_path / "bad.xml"
    path.write_text(text)
    with pytest.raises(RouteFileError) as err:
        load_routes(path)
    assert str(path) in str(err.value) and message in str(err.value)


def test_pose_at_interpolates_the_centerline_and_clips_to_the_route():
    route = load_routes(packaged_route_file())["31"]
    line, arc = route.centerline, route.arc_length
    x, y, heading = route.pose_at(arc[10])
    assert (x, y, heading) == pytest.approx(tuple(line[10]), abs=1e-9)
    mid = route.pose_at(0.5 * (arc[10] + arc[11]))
    assert mid[:2] == pytest.approx(tuple(0.5 * (line[10, :2] + line[11, :2])), abs=1e-9)
    assert route.pose_at(-5.0)[:2] == pytest.approx(tuple(line[0, :2]))
    assert route.pose_at(route.length + 5.0)[:2] == pytest.approx(tuple(line[-1, :2]))


def test_select_routes_keeps_the_order_and_names_missing_ids():
    from offenc_bench.suite.routes import select_routes

    assert [r.route_id for r in select_routes("routes_training.xml", ["46", "31"])] == ["46", "31"]
    assert len(select_routes("routes_devtest.xml")) == 4
    with pytest.raises(RouteFileError, match=r"routes_training\.xml: route ids \['x'\] not in the file"):
        select_routes("routes_training.xml", ["x"])
    with pytest.raises(RouteFileError, match="at least one route"):
        select_routes("routes_training.xml", [])
