"""The route-env kit: what a driving env on CARLA routes builds on, and what the built-in ``highway`` and
``bullet`` envs share. Public API for env plugins (its modules and their documented names), like
:mod:`offenc_bench.plugin_utils`, which re-exports its base class :class:`~offenc_bench.route_env.base.RouteDrivingEnv`.

- :mod:`~offenc_bench.route_env.base`: :class:`RouteDrivingEnv`, the episode on a route (route and spawn
  draws, lane-invasion counting, the reward, termination, the ``info`` contract, ``driving_state``); a
  subclass supplies its world, traffic, collision test and camera.
- :mod:`~offenc_bench.route_env.common`: option tables and episode checks (``RouteEnvMaker``,
  ``register_gymnasium_env``, ``step_outcome``, ...).
- :mod:`~offenc_bench.route_env.road`: the road model on highway-env's lanes (``RouteGeometry``,
  ``RoadLayout``, ``RouteNetwork``).
- :mod:`~offenc_bench.route_env.topdown`: the top-down view and the scene labels (``SceneLabels``).
- :mod:`~offenc_bench.route_env.recording`: the corpus recorders' autopilot and route sampling.
"""

import os

# pygame renders black frames with SDL's "dummy" driver; set ours before the kit's modules import highway-env
# (which imports pygame).
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
