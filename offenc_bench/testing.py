"""Conformance checks for plugins, in the spirit of gymnasium's ``check_env``: does a plugin keep the
contracts of :mod:`offenc_bench.contracts`? ``offenc-bench check-plugin NAME`` runs them on an installed
plugin; a plugin's own tests can call them directly::

    from offenc_bench.testing import check_encoder
    problems = check_encoder(my_spec)          # [] when it conforms
    assert not problems, "\\n".join(map(str, problems))

Each check returns a list of :class:`Problem` (what is wrong and how to fix it) instead of stopping at the
first, and never needs a GPU or a simulator server. What they check:

- ``check_encoder``: ``build(**options)`` gives an ``nn.Module``; on random clips (or state vectors) it
  returns the feature taps of the contract (:func:`offenc_bench.run.taps.check_taps`); frozen (eval mode, no
  gradients) it is deterministic, and a clip's features do not depend on the other clips of its batch; the
  spec pickles (the Ray executor sends specs to workers).
- ``check_head``: ``reduce`` reads only its tap and gives one feature vector or map per clip; ``build``
  gives actor and critic networks of the right output size whose last layer is an ``nn.Linear`` and
  through which gradients flow; the spec pickles.
- ``check_env``: the spaces (RGB uint8 frames, ``Box(-1, 1, (1,))`` steering), the ``info`` contract at
  reset and at every step (``lane_invasion``, ``collision``, ``route_id``, ``route_completion``,
  ``driving_state``), seeding (the same seed, the same frames), and ``metadata["render_fps"]``.
- ``check_algorithm``: a tiny training job on the ``highway`` env returns a ``TrainResult`` whose episodes
  match what ``on_episode`` reported, whose counts are consistent, and whose policy gives one action per env.
"""

from __future__ import annotations

import dataclasses
import math
import pickle
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from offenc_bench.contracts import (
    CLIP_FRAMES,
    STATE_KEYS,
    AlgorithmSpec,
    Budget,
    EncoderSpec,
    EnvSpec,
    HeadSpec,
    RewardCoefficients,
    TrainJob,
)
from offenc_bench.run.taps import check_taps

#: The info keys every env step (and reset) must carry (see :mod:`offenc_bench.contracts`).
STEP_INFO = ("lane_invasion", "collision", "route_id", "route_completion", "driving_state")
#: Image size the checks render envs and feed encoders at (small: the checks run on a laptop CPU).
CHECK_IMAGE = 32


@dataclasses.dataclass(frozen=True)
class Problem:
    """One way a plugin breaks a contract: ``what`` is wrong, ``fix`` says what to change."""

    plugin: str
    what: str
    fix: str

    def __str__(self) -> str:
        return f"{self.plugin}: {self.what}; fix: {self.fix}"


def _pickles(kind: str, spec: Any) -> list[Problem]:
    try:
        pickle.loads(pickle.dumps(spec))
    except Exception as err:  # noqa: BLE001 - any failure to pickle is the problem reported
        return [Problem(f"{kind} {spec.name}", f"the spec does not pickle ({type(err).__name__}: {err})",
                        "give build/reduce/make/train as module-level functions, not lambdas or closures "
                        "(the Ray executor sends specs to other processes)")]
    return []


def _clips(batch: int, size: int = CHECK_IMAGE, seed: int = 0) -> torch.Tensor:
    return torch.rand(batch, 3, CLIP_FRAMES, size, size, generator=torch.Generator().manual_seed(seed))


def check_encoder(spec: EncoderSpec, options: Mapping[str, Any] | None = None,
                  image_size: int = CHECK_IMAGE) -> list[Problem]:
    """The encoder contract for ``spec`` built with ``options`` (default: the plugin's defaults)."""
    who = f"encoder {spec.name}"
    problems = _pickles("encoder", spec)
    try:
        module = spec.build(**dict(options or {}))
    except Exception as err:  # noqa: BLE001
        return [*problems, Problem(who, f"build({dict(options or {})}) raised {type(err).__name__}: {err}",
                                   "build must work with the plugin's default options (pass options=...)")]
    if not isinstance(module, torch.nn.Module):
        return [*problems, Problem(who, f"build() returned {type(module).__name__}", "return a torch.nn.Module")]
    state = spec.observation == "state"
    inputs = torch.rand(4, len(STATE_KEYS)) if state else _clips(4, image_size)
    module.eval().requires_grad_(False)  # what the harness does to a frozen encoder
    try:
        with torch.no_grad():
            taps = module(inputs)
            again = module(inputs)
            alone = module(inputs[1:3])
    except Exception as err:  # noqa: BLE001
        shape = f"state {tuple(inputs.shape)}" if state else f"clips {tuple(inputs.shape)} float32 in [0, 1]"
        return [*problems, Problem(who, f"forward on {shape} raised {type(err).__name__}: {err}",
                                   "accept the input of the contract (offenc_bench.contracts)")]
    try:
        check_taps(taps, batch=4, who=who, observation=spec.observation)
    except ValueError as err:
        return [*problems, Problem(who, str(err), "return the taps of the contract (offenc_bench.contracts)")]
    for name, tensor in taps.items():
        if not torch.isfinite(tensor).all():
            problems.append(Problem(who, f"tap {name!r} has NaN or infinite values", "keep features finite"))
        if not torch.equal(tensor, again[name]):
            problems.append(Problem(who, f"tap {name!r} differs between two eval-mode forwards of the same input",
                                    "make eval mode deterministic (no dropout or sampling outside training)"))
        if not torch.allclose(tensor[1:3], alone[name], atol=1e-4, rtol=1e-4):
            problems.append(Problem(who, f"tap {name!r} of a clip changes with the other clips of its batch",
                                    "use per-sample normalisation in eval mode (GroupNorm, or BatchNorm's "
                                    "running statistics), never batch statistics"))
    if not spec.trainable and any(p.requires_grad for p in module.parameters()):
        problems.append(Problem(who, "parameters still require gradients after requires_grad_(False)",
                                "do not re-enable gradients inside forward"))
    return problems


def _taps_for() -> dict[str, torch.Tensor]:
    """A batch of 3 of every tap; fmap 4x4, as large as avg2d's two 2x2 convs need."""
    generator = torch.Generator().manual_seed(0)
    return {"fmap": torch.rand(3, 16, 1, 4, 4, generator=generator), "proj": torch.rand(3, 8, generator=generator),
            "state": torch.rand(3, len(STATE_KEYS), generator=generator)}


def check_head(spec: HeadSpec) -> list[Problem]:
    """The head contract: ``reduce`` on its tap, ``build`` for the actor (2 outputs) and the critic (1)."""
    who = f"head {spec.name}"
    problems = _pickles("head", spec)
    taps = _taps_for()
    try:
        reduced = spec.reduce({spec.tap: taps[spec.tap]})  # only its own tap: it must not read the others
    except KeyError as err:
        return [*problems, Problem(who, f"reduce reads the tap {err} besides its own {spec.tap!r}",
                                   "read only taps[spec.tap]")]
    except Exception as err:  # noqa: BLE001
        return [*problems, Problem(who, f"reduce raised {type(err).__name__}: {err}",
                                   f"reduce must accept the {spec.tap!r} tap of the contract")]
    if not isinstance(reduced, torch.Tensor) or reduced.shape[0] != 3:
        shape = tuple(reduced.shape) if isinstance(reduced, torch.Tensor) else type(reduced).__name__
        return [*problems, Problem(who, f"reduce gave {shape} for a batch of 3", "keep the batch axis first")]
    for outputs, role in ((2, "actor"), (1, "critic")):
        try:
            network = spec.build(tuple(reduced.shape[1:]), outputs)
            out = network(reduced)
        except Exception as err:  # noqa: BLE001
            problems.append(Problem(who, f"build({tuple(reduced.shape[1:])}, {outputs}) ({role}) failed: "
                                         f"{type(err).__name__}: {err}", "build for the reduced feature shape"))
            continue
        if tuple(out.shape) != (3, outputs):
            problems.append(Problem(who, f"the {role} network gives {tuple(out.shape)}, not (3, {outputs})",
                                    "map (B, *feature_shape) to (B, output_dim)"))
            continue
        last = [m for m in network.modules() if not list(m.children())][-1:]
        if not last or not isinstance(last[0], torch.nn.Linear):
            problems.append(Problem(who, f"the {role} network's last layer is not an nn.Linear",
                                    "end with nn.Linear (the algorithm re-draws it at its own init gain)"))
        out.sum().backward()
        if not any(p.grad is not None and p.grad.abs().sum() > 0 for p in network.parameters()):
            problems.append(Problem(who, f"no gradient reaches the {role} network's parameters",
                                    "do not detach inside the network"))
    return problems


def _route():
    from offenc_bench.suite.routes import load_routes, packaged_route_file

    return load_routes(packaged_route_file())["31"]


def check_env(spec: EnvSpec, options: Mapping[str, Any] | None = None, steps: int = 30) -> list[Problem]:
    """The env contract: spaces, the info contract, seeding and the frame rate (``options`` default to
    ``image_size`` 32 where the env takes one)."""
    who = f"env {spec.name}"
    problems = _pickles("env", spec)
    opts = dict({"image_size": CHECK_IMAGE} if options is None else options)

    def make() -> Any:
        return spec.make(routes=[_route()], max_steps=steps, reward=RewardCoefficients(), **opts)

    try:
        env, twin = make(), make()
    except Exception as err:  # noqa: BLE001
        return [*problems, Problem(who, f"make(routes=[route 31], max_steps={steps}, reward=..., **{opts}) raised "
                                        f"{type(err).__name__}: {err}", "make must build the env from a route list")]
    try:
        problems += _env_spaces(who, env)
        frame, info = env.reset(seed=7)
        twin_frame, _ = twin.reset(seed=7)
        problems += _frame(who, "reset", frame) + _info(who, "reset", info, ("driving_state",))
        if isinstance(frame, np.ndarray) and not np.array_equal(frame, twin_frame):
            problems.append(Problem(who, "two envs reset with seed 7 show different frames",
                                    "draw every random choice from the generator reset(seed=...) seeds"))
        fps = env.metadata.get("render_fps")
        if not isinstance(fps, int | float) or fps <= 0:
            problems.append(Problem(who, f"metadata['render_fps'] is {fps!r}",
                                    "set it to the env's steps per second (1 / dt): clips are sampled at it"))
        rng = np.random.default_rng(0)
        for step in range(steps):
            action = rng.uniform(-0.3, 0.3, (1,)).astype(np.float32)
            frame, reward, terminated, truncated, info = env.step(action)
            twin_out = twin.step(action)
            if step == 0:
                problems += _frame(who, "step", frame) + _info(who, "step", info, STEP_INFO)
                if not isinstance(reward, int | float | np.floating) or not math.isfinite(float(reward)):
                    problems.append(Problem(who, f"step's reward is {reward!r}", "return a finite float"))
            if not np.array_equal(frame, twin_out[0]) or reward != twin_out[1]:
                problems.append(Problem(who, f"two envs seeded alike diverge at step {step + 1}",
                                        "keep every random draw on the env's seeded generator"))
                break
            if terminated or truncated:
                break
    except Exception as err:  # noqa: BLE001
        problems.append(Problem(who, f"reset/step raised {type(err).__name__}: {err}", "see the traceback"))
    finally:
        env.close()
        twin.close()
    return problems


def _env_spaces(who: str, env: Any) -> list[Problem]:
    import gymnasium as gym

    found = []
    space = env.action_space
    if not (isinstance(space, gym.spaces.Box) and space.shape == (1,) and float(space.low[0]) == -1.0
            and float(space.high[0]) == 1.0):
        found.append(Problem(who, f"action space {space}", "use Box(-1, 1, (1,), float32): steering only"))
    obs = env.observation_space
    if not (isinstance(obs, gym.spaces.Box) and obs.dtype == np.uint8 and len(obs.shape) == 3 and obs.shape[2] == 3):
        found.append(Problem(who, f"observation space {obs}", "use Box(0, 255, (H, W, 3), uint8): one RGB frame"))
    return found


def _frame(who: str, where: str, frame: Any) -> list[Problem]:
    if not (isinstance(frame, np.ndarray) and frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3):
        shape = (frame.dtype, frame.shape) if isinstance(frame, np.ndarray) else type(frame).__name__
        return [Problem(who, f"{where} returned the observation {shape}", "return one RGB frame uint8 (H, W, 3)")]
    return []


def _info(who: str, where: str, info: Mapping[str, Any], keys: tuple[str, ...]) -> list[Problem]:
    missing = [k for k in keys if k not in info]
    if missing:
        return [Problem(who, f"{where}'s info lacks {', '.join(missing)}",
                        f"put {', '.join(keys)} in the info of every {where} (offenc_bench.contracts)")]
    state = info["driving_state"]
    if (not isinstance(state, tuple | list) or len(state) != len(STATE_KEYS)
            or not all(isinstance(v, int | float) and math.isfinite(v) for v in state)):
        return [Problem(who, f"{where}'s info['driving_state'] is {state!r}",
                        f"give a tuple of {len(STATE_KEYS)} finite floats in the order of STATE_KEYS "
                        f"({', '.join(STATE_KEYS)})")]
    return []


def check_algorithm(spec: AlgorithmSpec, options: Mapping[str, Any] | None = None,
                    make_env: Callable[[int], Any] | None = None) -> list[Problem]:
    """A tiny training job (two envs of ``highway`` at 32 px, a random width-4 encoder, ``avg1d_s``, 64 env
    steps): the ``TrainResult`` it returns against what ``on_episode`` saw."""
    from offenc_bench.plugins import get_registry

    who = f"algorithm {spec.name}"
    problems = _pickles("algorithm", spec)
    registry = get_registry()
    if make_env is None:
        env_spec = registry.get("env", "highway")

        def make_env(index: int) -> Any:
            return env_spec.make(routes=[_route()], max_steps=12, reward=RewardCoefficients(), image_size=CHECK_IMAGE)

    encoder_spec = registry.get("encoder", "random")
    encoder = encoder_spec.build(width=4).eval().requires_grad_(False)
    seen: list[Any] = []
    with tempfile.TemporaryDirectory() as log_dir:
        job = TrainJob(make_env=make_env, num_envs=2, encoder=encoder, encoder_spec=encoder_spec,
                       head=registry.get("head", "avg1d_s"), seed=0, budget=Budget(env_steps=64),
                       options={**dict(spec.defaults), **dict(options or {})}, log_dir=Path(log_dir),
                       on_episode=seen.append)
        try:
            result = spec.train(job)
        except Exception as err:  # noqa: BLE001
            return [*problems, Problem(who, f"train() on a tiny job raised {type(err).__name__}: {err}",
                                       "train must run any TrainJob (see offenc_bench.contracts.TrainJob)")]
    if list(result.episodes) != seen:
        problems.append(Problem(who, "TrainResult.episodes differ from the episodes on_episode reported",
                                "return every finished episode, in the order reported"))
    if result.env_steps < 64 or result.env_steps < sum(e.steps for e in result.episodes):
        problems.append(Problem(who, f"env_steps {result.env_steps} is below the budget (64) or the episodes' "
                                     "steps", "count every env step of every env"))
    if [e.episode for e in result.episodes] != list(range(len(result.episodes))):
        problems.append(Problem(who, "episode numbers are not 0, 1, 2, ...", "number episodes in finishing order"))
    if result.policy is not None:
        from offenc_bench.rl.vecenv import EncodedVecEnv

        vec = EncodedVecEnv([make_env(0), make_env(1)], encoder, job.head, seeds=[0, 1])
        try:
            actions = result.policy(vec.get_observations())
        except Exception as err:  # noqa: BLE001
            problems.append(Problem(who, f"the policy raised {type(err).__name__}: {err} on the adapter's "
                                         "observations", "map EncodedVecEnv's observations to actions"))
        else:
            if not isinstance(actions, torch.Tensor) or tuple(actions.shape) != (2, 1):
                shape = tuple(actions.shape) if isinstance(actions, torch.Tensor) else type(actions).__name__
                problems.append(Problem(who, f"the policy gives {shape} for 2 envs", "return (N, 1) steering"))
        finally:
            vec.close()
    return problems
