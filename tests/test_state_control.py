"""The ``state`` control: the env contract's ``driving_state``, the scaler and fc heads, the adapter's state
observation, and the suite's ``controls:`` key."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from offenc_bench_plugins.encoders.state import SCALES, build
from report_synthetic import write_run
from test_vecenv import LaneToyEnv

from offenc_bench import RewardCoefficients
from offenc_bench.contracts import STATE_GAP_CAP, STATE_KEYS
from offenc_bench.plugins import get_registry
from offenc_bench.report.aggregate import improvement
from offenc_bench.report.build import Settings, build_report
from offenc_bench.rl.vecenv import EncodedVecEnv
from offenc_bench.route_env.road import RouteGeometry
from offenc_bench.run.components import probe_shapes, reduced_shape
from offenc_bench.run.preflight import check_suite
from offenc_bench.run.taps import check_taps
from offenc_bench.suite.errors import SuiteError
from offenc_bench.suite.load import load_suite
from offenc_bench.suite.routes import select_routes

REGISTRY = get_registry()


class StateToyEnv(LaneToyEnv):
    """The lane toy whose info carries ``driving_state`` (its lateral offset x first), as our envs do."""

    def _info(self, invasion: bool, collision: bool) -> dict:
        return {**super()._info(invasion, collision), "driving_state": (self.x, 0.0, 0.0, STATE_GAP_CAP, 8.0)}


@pytest.mark.parametrize("name", ["highway", "bullet"])
def test_every_env_hands_out_its_driving_state_at_reset_and_every_step(name):
    routes = select_routes("routes_training.xml", ["31"])
    env = REGISTRY.get("env", name).make(routes=routes, max_steps=50, reward=RewardCoefficients(), image_size=32)
    try:
        _, info = env.reset(seed=0)
        states = [info["driving_state"]]
        for _ in range(5):
            *_, info = env.step(np.array([0.3], np.float32))
            states.append(info["driving_state"])
        truth = env.driving_state()
    finally:
        env.close()
    for state in states:
        assert isinstance(state, tuple) and len(state) == len(STATE_KEYS) and all(map(math.isfinite, state))
    expected = [min(truth[k], STATE_GAP_CAP) if k == "gap_ahead" else truth[k] for k in STATE_KEYS]
    assert states[-1] == pytest.approx(expected)
    assert 0 <= states[-1][STATE_KEYS.index("gap_ahead")] <= STATE_GAP_CAP
    assert states[-1][STATE_KEYS.index("heading_error")] > states[0][STATE_KEYS.index("heading_error")]  # steered left


def test_curvature_ahead_is_positive_on_a_left_bend_and_zero_on_a_straight():
    radius = 100.0
    angles = np.linspace(0.0, math.pi / 2, 200)
    line = np.stack([radius * np.sin(angles), radius * (1 - np.cos(angles)), angles], axis=1)
    arc = radius * angles
    bend = RouteGeometry(line, arc)
    assert bend.curvature_ahead(30.0, 20.0) == pytest.approx(1 / radius, rel=0.02)
    mirrored = RouteGeometry(line * [1, -1, -1], arc)
    assert mirrored.curvature_ahead(30.0, 20.0) == pytest.approx(-1 / radius, rel=0.02)
    straight = RouteGeometry(np.array([[0.0, 0, 0], [100.0, 0, 0]]), np.array([0.0, 100.0]))
    assert straight.curvature_ahead(10.0, 20.0) == pytest.approx(0.0, abs=1e-9)


def test_the_state_encoder_scales_the_vector_into_its_one_tap():
    encoder = build()
    state = torch.tensor([[1.75, 0.1, 0.01, STATE_GAP_CAP, 10.0], [0.0, 0.0, 0.0, 0.0, 0.0]])
    taps = encoder(state)
    assert set(taps) == {"state"} and torch.allclose(taps["state"][0], torch.ones(5))
    check_taps(taps, batch=2, observation="state")
    assert list(SCALES) == list(STATE_KEYS)
    with pytest.raises(ValueError, match=r"driving_state vectors \(B, 5\)"):
        encoder(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="takes no options"):
        build(width=8)
    with pytest.raises(ValueError, match=r"taps \['state'\] that an encoder of frames does not return"):
        check_taps({"fmap": torch.rand(2, 4, 1, 2, 2), "state": torch.rand(2, 5)})
    with pytest.raises(ValueError, match="lacks 'state'"):
        check_taps({}, observation="state")


def test_state_shapes_pair_with_fc_heads_only():
    shapes = probe_shapes(build(), (32, 32, 3), "state")
    assert shapes == {"state": [len(STATE_KEYS)]}
    for size, hidden in (("s", 200), ("xl", 400)):
        head = REGISTRY.get("head", f"fc_{size}")
        assert reduced_shape(head, shapes) == (len(STATE_KEYS),)
        net = head.build((len(STATE_KEYS),), 2)
        assert net.fc[0].out_features == hidden and net(torch.zeros(3, len(STATE_KEYS))).shape == (3, 2)
    with pytest.raises(ValueError, match="it is a state encoder: it pairs with the heads that read 'state'"):
        reduced_shape(REGISTRY.get("head", "avg2d_s"), shapes)
    with pytest.raises(ValueError, match="the 'state' tap is the state control's"):
        reduced_shape(REGISTRY.get("head", "fc_s"), {"fmap": [8, 1, 2, 2]})


@pytest.mark.parametrize("pipeline", ["sequential", "overlapped"])
def test_the_adapter_feeds_each_envs_state_and_the_same_episodes_as_frames(pipeline):
    head = REGISTRY.get("head", "fc_s")
    seeds = [0, 1, 2, 3]
    vec = EncodedVecEnv([StateToyEnv() for _ in seeds], build(), head, seeds=seeds, observation="state",
                        pipeline=pipeline)
    frames = EncodedVecEnv([StateToyEnv() for _ in seeds], build(), head, seeds=seeds, observation="state")
    try:
        assert vec.obs_shape == (len(STATE_KEYS),)
        xs = [StateToyEnv() for _ in seeds]
        expected = [env.reset(seed=s)[1]["driving_state"][0] / SCALES["lateral_offset"] for env, s in zip(xs, seeds)]
        assert vec.get_observations()["policy"][:, 0].tolist() == pytest.approx(expected)
        actions = torch.linspace(-1, 1, 4).view(4, 1)
        for _ in range(60):  # through episode ends: a reset's state comes from reset's info
            obs, *_ = vec.step(actions)
            other, *_ = frames.step(actions)
            assert torch.equal(obs["policy"], other["policy"])
        assert vec.episodes and vec.episodes == frames.episodes
    finally:
        vec.close()
        frames.close()


def test_an_env_without_driving_state_is_named():
    with pytest.raises(ValueError, match="has no 'driving_state', which the state control reads"):
        EncodedVecEnv([LaneToyEnv()], build(), REGISTRY.get("head", "fc_s"), observation="state")
    with pytest.raises(ValueError, match="never trained by the RL loss"):
        EncodedVecEnv([StateToyEnv()], build(), REGISTRY.get("head", "fc_s"), observation="state",
                      trainable_encoder=True)


SUITE = """\
suite: controls
routes: {{file: routes_training.xml, ids: ["31"]}}
env: {{name: highway, options: {{image_size: 32}}}}
encoders: [{{name: random, options: {{width: 8}}}}]
heads: [avg1d_s]
controls: {controls}
seeds: [0, 1]
num_envs: 2
budget: {{env_steps: 64}}
"""


def write_suite(tmp_path: Path, controls: str) -> Path:
    path = tmp_path / "suite.yaml"
    path.write_text(SUITE.format(controls=controls))
    return path


def test_controls_run_every_seed_beside_the_matrix_and_are_checked(tmp_path):
    suite = load_suite(write_suite(tmp_path, "[{encoder: state, head: fc_s}]"), registry=REGISTRY)
    cells = [(r.encoder.name, r.head.name, r.seed, r.control) for r in suite.runs()]
    assert cells == [("state", "fc_s", 0, True), ("state", "fc_s", 1, True),
                     ("random", "avg1d_s", 0, False), ("random", "avg1d_s", 1, False)]
    found = check_suite(suite, REGISTRY)
    assert found["features"]["state/fc_s"] == [len(STATE_KEYS)]

    bad = load_suite(write_suite(tmp_path, "[{encoder: state, head: avg2d_s}]"), registry=REGISTRY)
    with pytest.raises(SuiteError, match=r"suite.yaml:6: controls\[0\].*control state x avg2d_s.*fc_s and fc_xl"):
        check_suite(bad, REGISTRY)


@pytest.mark.parametrize(
    ("controls", "message"),
    [
        ("[{encoder: state, head: fc_s}, {encoder: state, head: fc_s}]", "state x fc_s is already a row"),
        ("[{encoder: random, head: avg1d_s}]", "random x avg1d_s is already a row"),
        ("[{encoder: stat, head: fc_s}]", "unknown encoder 'stat'"),
        ("[{encoder: {name: moco, checkpoint: m.pt}, head: fc_s}]", "a control's encoder loads no checkpoint file"),
        ("[{encoder: state}]", "head"),
    ],
)
def test_bad_controls_are_refused_with_the_line(tmp_path, controls, message):
    with pytest.raises(SuiteError, match=message) as err:
        load_suite(write_suite(tmp_path, controls), registry=REGISTRY)
    assert "suite.yaml:6" in str(err.value)


# -- the report: controls are marked, never ranked, and decide whether the board is valid ----------------------


def write_board(root: Path, state_curves: tuple[str, str] | None = None) -> Path:
    for encoder in ("random", "moco"):
        for seed in (0, 1, 2):
            write_run(root, "board", encoder, "avg2d_s", seed, schema=2, episodes=120)
    for seed in (0, 1, 2):
        write_run(root, "board", "state", "fc_s", seed, schema=2, episodes=120, control=True,
                  curves_of=state_curves)
    return root / "board"


def test_the_report_marks_controls_normalises_auc_and_gives_the_verdict(tmp_path):
    report = build_report([write_board(tmp_path / "runs")], tmp_path / "report", settings=Settings(resamples=200))
    assert not report.issues  # the control is a row of its own, not a missing matrix cell
    rows = json.loads((tmp_path / "report" / "leaderboard.json").read_text())["rows"]
    assert [(r["encoder"], r["control"]) for r in rows] == [("moco", False), ("random", False), ("state", True)]
    auc = {r["encoder"]: r["auc"] for r in rows}
    assert auc["random"] == pytest.approx(0.0, abs=0.15) and auc["state"] == pytest.approx(1.0, abs=0.15)
    assert 0.2 < auc["moco"] < 0.95  # learns faster than random, slower than the state control
    pairs = json.loads((tmp_path / "report" / "leaderboard.json").read_text())["probability_of_improvement"]
    assert pairs and all("state" not in (p["x"], p["y"]) for p in pairs)
    (verdict,) = report.verdicts
    assert verdict.valid is True and "P(state/fc_s > random/avg2d_s)" in verdict.text
    markdown = (tmp_path / "report" / "leaderboard.md").read_text()
    assert "Valid board: board: valid" in markdown and "| state (control) | fc_s |" in markdown


def test_the_verdict_names_the_weakest_of_several_random_rows_once(tmp_path):
    runs = write_board(tmp_path / "runs")
    for encoder in ("random", "moco"):  # a head board: one random row per head
        for seed in (0, 1, 2):
            write_run(tmp_path / "runs", "board", encoder, "pro1d_s", seed, schema=2, episodes=120)
    report = build_report([runs], tmp_path / "report", settings=Settings(resamples=200))
    (verdict,) = report.verdicts
    assert verdict.valid is True
    state = next(e for e in report.entries if e.control)
    randoms = [e for e in report.entries if e.encoder == "random"]
    weakest = min(randoms, key=lambda r: improvement(state, r, Settings(resamples=200)).low)
    assert "the lowest lower bound of P(state/fc_s > random) over the 2 random rows is" in verdict.text
    assert f"(weakest: P(state/fc_s > {weakest.name}) = " in verdict.text
    assert verdict.text.count("P(state/fc_s > random/") == 1
    # the head board's ranking metric as a grid, beside the paper's min-max heatmap
    auc = {f.name: f for f in report.figures}["heads-auc"]
    assert auc.png.stat().st_size > 0 and "random row with the same head (0" in auc.caption
    assert "heads-auc" in (tmp_path / "report" / "index.html").read_text()


def test_a_state_control_that_does_not_beat_random_makes_the_board_invalid(tmp_path):
    runs = write_board(tmp_path / "runs", state_curves=("random", "avg2d_s"))
    report = build_report([runs], tmp_path / "report", settings=Settings(resamples=200))
    (verdict,) = report.verdicts
    assert verdict.valid is False
    assert "reaches only" in verdict.text and "is not separated from random/avg2d_s" in verdict.text
    assert "**Board not valid**" in (tmp_path / "report" / "leaderboard.md").read_text()


def test_a_board_without_a_state_control_says_it_cannot_tell(tmp_path):
    for seed in (0, 1):
        write_run(tmp_path / "runs", "plain", "random", "avg2d_s", seed, schema=2)
    report = build_report([tmp_path / "runs"], tmp_path / "report", settings=Settings(resamples=200))
    assert [v.valid for v in report.verdicts] == [None] and "no `state` control" in report.verdicts[0].text
    row = json.loads((tmp_path / "report" / "leaderboard.json").read_text())["rows"][0]
    assert row["auc"] is None  # no references: no normalised AUC
