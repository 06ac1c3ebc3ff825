"""The ``bullet`` env's ``renderer`` option: pybullet's EGL plugin gives the TinyRenderer's frames within
:data:`EGL_TOLERANCE`; ``auto`` picks EGL only where an NVIDIA GPU is; a plugin that cannot load is one
clear error."""

from __future__ import annotations

import numpy as np
import pytest
from offenc_bench_plugins.envs.bullet import render as bullet_render
from offenc_bench_plugins.envs.bullet import BulletDrivingEnv
from offenc_bench_plugins.envs.bullet.render import EGL_TOLERANCE, egl_plugin, resolve_renderer
from offenc_bench_plugins.envs.bullet.sheet import pure_pursuit

from offenc_bench.plugin_utils import load_routes, packaged_route_file


def _egl_loads() -> bool:
    import pybullet
    from pybullet_utils.bullet_client import BulletClient

    if egl_plugin() is None:
        return False
    client = BulletClient(connection_mode=pybullet.DIRECT)
    try:
        with bullet_render._silence_c_output():
            return client.loadPlugin(egl_plugin(), "_eglRendererPlugin") >= 0
    finally:
        client.disconnect()


def _frames(renderer: str, route: str, steps: int = 24) -> np.ndarray:
    routes = load_routes(packaged_route_file())
    env = BulletDrivingEnv(routes=[routes[route]], image_size=48, traffic=2.0, renderer=renderer)
    try:
        frames = [env.reset(seed=3)[0]]
        for _ in range(steps):
            frame, _, terminated, truncated, _ = env.step(pure_pursuit(env))
            frames.append(frame)
            if terminated or truncated:
                break
        return np.stack(frames).astype(np.int16)
    finally:
        env.close()


@pytest.mark.skipif(not _egl_loads(), reason="pybullet's EGL plugin does not load here (no libEGL)")
def test_egl_frames_are_tinyrenderers_within_the_stated_tolerance():
    for route in ("31", "46"):
        tiny, egl = _frames("tiny", route), _frames("egl", route)
        assert tiny.shape == egl.shape
        difference = np.abs(tiny - egl)
        assert difference.mean() <= EGL_TOLERANCE["mean_abs"], difference.mean()
        assert (difference.max(axis=-1) > 32).mean() <= EGL_TOLERANCE["share_over_32"]
        assert difference.mean() > 0  # two rasterisers, not one path twice
        # the scene is there: textured bodies, not blank shapes (the mean colours agree per channel)
        assert np.abs(tiny.mean(axis=(0, 1, 2)) - egl.mean(axis=(0, 1, 2))).max() < 12


def test_auto_is_egl_only_where_an_nvidia_gpu_is(monkeypatch):
    monkeypatch.setattr("glob.glob", lambda pattern: [])
    assert resolve_renderer("auto") == "tiny"
    monkeypatch.setattr("glob.glob", lambda pattern: ["/dev/nvidia0"] if "nvidia" in pattern else [])
    assert resolve_renderer("auto") == ("egl" if egl_plugin() else "tiny")
    assert resolve_renderer("tiny") == "tiny" and resolve_renderer("egl") == "egl"


def test_an_egl_plugin_that_cannot_load_is_one_clear_error(monkeypatch):
    monkeypatch.setattr(bullet_render, "egl_plugin", lambda: None)
    env = BulletDrivingEnv(routes=[load_routes(packaged_route_file())["31"]], image_size=32, renderer="egl")
    with pytest.raises(RuntimeError, match="renderer: 'egl', but pybullet's EGL plugin did not load.*use renderer: 'tiny'"):
        env.reset(seed=0)
    env.close()
    with pytest.raises(ValueError, match="renderer"):
        BulletDrivingEnv(routes=[load_routes(packaged_route_file())["31"]], image_size=32, renderer="vulkan")
