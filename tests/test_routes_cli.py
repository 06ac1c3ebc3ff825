"""``offenc-bench routes``: the listing of packaged and third-party route files, PNGs, and bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from offenc_bench.cli import main
from offenc_bench.suite.route_listing import summarise
from offenc_bench.suite.routes import load_routes, packaged_route_file

THIRD_PARTY = """<?xml version="1.0"?>
<routes>
  <route id="a1" town="Town10HD">
    <weather cloudiness="10"/>
    <waypoint x="0" y="0" yaw="0" z="0.5"/>
    <waypoint x="50" y="0" yaw="0"/>
    <waypoint x="80" y="30" yaw="90"/>
  </route>
  <route id="b 2" town="Town02">
    <waypoint x="0" y="0" yaw="180"/>
    <waypoint x="-40" y="0" yaw="180"/>
  </route>
</routes>
"""


def _json(capsys, argv):
    assert main([*argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_default_listing_is_the_packaged_training_file(capsys):
    data = _json(capsys, ["routes"])
    routes = load_routes(packaged_route_file())
    assert data["file"] == str(packaged_route_file())
    assert [r["route_id"] for r in data["routes"]] == [str(i) for i in range(50)]
    by_id = {r["route_id"]: r for r in data["routes"]}
    assert {r["town"] for r in data["routes"]} == {"Town01", "Town03", "Town04", "Town06"}
    assert by_id["31"]["town"] == "Town04" and by_id["46"]["town"] == "Town06"
    for route_id, row in by_id.items():
        assert row["length_m"] > 0 and row["length_m"] == pytest.approx(routes[route_id].length)
        assert row["waypoints"] == len(routes[route_id].waypoints)
        assert row["png"] is None
    # route 31 (Town04) makes three quarter-turns one way and one the other on the way round
    assert by_id["31"]["left_turns"] + by_id["31"]["right_turns"] >= 3


def test_packaged_name_and_table_output(capsys):
    assert main(["routes", "routes_devtest.xml"]) == 0
    out = capsys.readouterr().out
    assert "routes_devtest.xml: 4 routes" in out
    for town in ("Town01", "Town03", "Town04", "Town06"):
        assert town in out
    assert "length m" in out


def test_a_third_party_route_file_works(tmp_path, capsys):
    path = tmp_path / "mine.xml"
    path.write_text(THIRD_PARTY)
    data = _json(capsys, ["routes", str(path)])
    assert data["file"] == str(path)
    first, second = data["routes"]
    assert (first["route_id"], first["town"], first["waypoints"]) == ("a1", "Town10HD", 3)
    # 50 m straight, then a quarter turn through (80, 30): between 50 + 42.4 (chord) and 50 + 47.1 (arc)
    assert 92.4 < first["length_m"] < 98.0
    # CARLA's +90 deg yaw is a right turn for the driver (left-handed frame)
    assert (first["left_turns"], first["right_turns"]) == (0, 1)
    assert first["total_turn_deg"] == pytest.approx(90, abs=3)
    assert 20 < first["min_radius_m"] < 40
    assert second["length_m"] == pytest.approx(40.0, abs=1e-6)
    assert second["min_radius_m"] is None  # straight: no finite radius, JSON null


def test_pngs_are_written_and_show_the_route(tmp_path, capsys):
    import matplotlib.image

    path = tmp_path / "mine.xml"
    path.write_text(THIRD_PARTY)
    out = tmp_path / "png"
    data = _json(capsys, ["routes", str(path), "--png", str(out)])
    files = sorted(p.name for p in out.iterdir())
    assert files == ["route-a1.png", "route-b_2.png"]  # unsafe characters replaced
    assert [r["png"] for r in data["routes"]] == [str(out / "route-a1.png"), str(out / "route-b_2.png")]
    image = matplotlib.image.imread(out / "route-a1.png")
    assert image.shape[0] >= 200 and image.shape[1] >= 200
    rgb = image[..., :3]
    assert rgb.std() > 0.05  # not blank
    # the centre line (dark grey) and the start (green) and end (red) markers are drawn
    dark = (rgb.max(axis=2) < 0.35).sum()
    green = ((rgb[..., 1] > 0.5) & (rgb[..., 0] < 0.3) & (rgb[..., 2] < 0.3)).sum()
    red = ((rgb[..., 0] > 0.7) & (rgb[..., 1] < 0.3) & (rgb[..., 2] < 0.3)).sum()
    assert dark > 200 and green > 10 and red > 10


def test_summary_radius_of_a_circular_quarter_turn():
    path_routes = load_routes(packaged_route_file())
    summary = summarise(path_routes["0"])
    assert summary.waypoints == 11 and math.isfinite(summary.min_radius_m) and summary.min_radius_m > 1


BAD = [
    (None, "not found"),
    ("not xml at all <", "not valid XML (line 1"),
    ("", "not valid XML"),
    ('<scenarios><route id="1"/></scenarios>', "not a CARLA route file (found <scenarios>)"),
    ("<routes>\n</routes>", "found <routes> without <route> elements"),
    ('<routes>\n<route id="4" town="T">\n<waypoint x="0" y="0" yaw="0"/>\n</route></routes>',
     ":2: route 4 has 1 waypoint(s); a route needs at least two"),
    ('<routes><route id="5">\n<waypoint x="0" y="0"/>\n<waypoint x="1" y="0" yaw="0"/></route></routes>',
     ":2: route 5: <waypoint> yaw is missing; every <waypoint> needs numeric x, y and yaw"),
    ('<routes><route id="6">\n<waypoint x="0" y="0" yaw="0"/>\n<waypoint x="east" y="0" yaw="0"/></route></routes>',
     ":3: route 6: <waypoint> x is 'east'"),
    ('<routes><route id="6"><waypoint x="0" y="nan" yaw="0"/><waypoint x="1" y="0" yaw="0"/></route></routes>',
     "route 6: <waypoint> y is 'nan'"),
    ('<routes>\n<route id="7"><waypoint x="0" y="0" yaw="0"/><waypoint x="1" y="0" yaw="0"/></route>\n'
     '<route id="7"><waypoint x="0" y="0" yaw="0"/><waypoint x="1" y="0" yaw="0"/></route>\n</routes>',
     ":3: route id '7' appears twice (lines 2 and 3)"),
    ('<routes><route town="T"><waypoint x="0" y="0" yaw="0"/></route></routes>', "has no id attribute"),
]


@pytest.mark.parametrize(("text", "message"), BAD)
def test_bad_route_files_exit_2_naming_the_file(tmp_path, capsys, text, message):
    path = tmp_path / "bad.xml"
    if text is not None:
        path.write_text(text)
    assert main(["routes", str(path)]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err  # one line: greppable, copyable
    assert lines[0].startswith("error: ") and str(path) in lines[0] and message in lines[0]


@pytest.mark.parametrize(("text", "form"), [(t, f) for t, f in BAD if t is not None and "twice" not in f])
def test_format_errors_show_the_allowed_form(tmp_path, capsys, text, form):
    path = tmp_path / "bad.xml"
    if text is not None:
        path.write_text(text)
    main(["routes", str(path)])
    err = capsys.readouterr().err
    assert "<waypoint" in err and "yaw" in err  # the message says what a valid file looks like


def test_loading_a_missing_path_names_it_and_the_form(tmp_path):
    from offenc_bench.suite.routes import RouteFileError

    with pytest.raises(RouteFileError, match=r"gone\.xml: cannot read route file .*expected CARLA route XML"):
        load_routes(tmp_path / "gone.xml")


def test_a_missing_name_lists_the_packaged_files(capsys):
    assert main(["routes", "no_such_routes.xml"]) == 2
    err = capsys.readouterr().err
    assert "no_such_routes.xml" in err and "routes_training.xml, routes_devtest.xml" in err


def test_carla_frame_round_trip():
    import xml.etree.ElementTree as ET

    path = packaged_route_file()
    raw = next(r for r in ET.parse(path).getroot() if r.get("id") == "31")
    in_file = np.array([[float(w.get(k)) for k in ("x", "y", "yaw")] for w in raw.findall("waypoint")])
    route = load_routes(path)["31"]
    # the file's own numbers come back from the mirrored waypoints
    np.testing.assert_allclose(route.carla_waypoints, in_file, atol=1e-9)
    x, y, yaw = route.carla_pose_at(0.0)
    assert (x, y) == pytest.approx(tuple(in_file[0, :2]), abs=1e-6)
    assert math.remainder(yaw - in_file[0, 2], 360) == pytest.approx(0, abs=6)
