"""Resuming a run mid-way: the pieces an algorithm saves between iterations and restores after a kill.

A resume state is plain data (dicts, lists, numbers, tensors), written atomically with ``torch.save`` and
read back with ``weights_only=True``: nothing in it is executed when it is loaded. Its parts:

- the process's random generators (:func:`global_rng_state`): Python's, NumPy's global one, torch's (and
  every CUDA device's), which draw the action noise and the minibatch order;
- the envs (:meth:`offenc_bench.rl.vecenv.EncodedVecEnv.resume_state`): an env's episode in progress is
  not pickled (a simulator, a renderer, a server connection seldom can be) but *replayed*: a fresh env is
  reset from the generator state its episode began with (:func:`generator_state`, gymnasium's
  ``np_random``) and given the episode's actions again, at most one episode's steps per env. That is
  exact for an env whose episodes depend on its ``np_random`` and the actions only, as the env contract
  asks (``offenc_bench/route_env/base.py``: "a seed gives the same episodes"); an env that keeps other state across
  episodes (a counter, a second generator) replays to another frame, which the saved digest of each env's
  observation catches (:class:`ResumeMismatch`), and the run starts again from the beginning instead;
- the algorithm's own (networks, optimiser, its coefficients, the iteration), which it adds itself.
"""

from __future__ import annotations

import copy
import hashlib
import random
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from offenc_bench.results.atomic import atomic_open

#: Bumped when the layout of :meth:`EncodedVecEnv.resume_state` changes; an older state is not resumed.
RESUME_VERSION = 1


class ResumeMismatch(RuntimeError):
    """A saved state does not fit what it is restored into (another layout, or an env that replays to
    other frames): the run cannot continue from it and starts again."""


def generator_state(env: gym.Env) -> dict[str, Any] | None:
    """A copy of the env's ``np_random`` bit-generator state (what its next ``reset()`` draws from); None
    for an env without one."""
    generator = getattr(env.unwrapped, "_np_random", None)
    if not isinstance(generator, np.random.Generator):
        return None
    return copy.deepcopy(generator.bit_generator.state)


def restore_generator(env: gym.Env, state: dict[str, Any]) -> None:
    """Give ``env`` a ``np_random`` in ``state`` (from :func:`generator_state`)."""
    name = state.get("bit_generator")
    bit_generator = getattr(np.random, str(name), None)
    if not (isinstance(bit_generator, type) and issubclass(bit_generator, np.random.BitGenerator)):
        raise ResumeMismatch(f"unknown bit generator {name!r} in the saved env state")
    fresh = bit_generator()
    fresh.state = state
    env.unwrapped.np_random = np.random.Generator(fresh)


def stack_digest(stack: torch.Tensor | np.ndarray) -> str:
    """sha256 of one env's observation before encoding (its uint8 clip, or its state vector)."""
    array = stack.detach().cpu().numpy() if isinstance(stack, torch.Tensor) else np.asarray(stack)
    return hashlib.sha256(np.ascontiguousarray(array).tobytes()).hexdigest()


def global_rng_state() -> dict[str, Any]:
    """Python's, NumPy's global and torch's generators (CUDA's too where initialised), as plain data."""
    numpy_state = np.random.get_state(legacy=False)
    numpy_state["state"] = {"key": numpy_state["state"]["key"].tolist(), "pos": int(numpy_state["state"]["pos"])}
    state: dict[str, Any] = {"python": random.getstate(), "numpy": numpy_state, "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_global_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`global_rng_state` saved."""
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    numpy_state = dict(state["numpy"])
    numpy_state["state"] = {"key": np.asarray(numpy_state["state"]["key"], dtype=np.uint32),
                            "pos": numpy_state["state"]["pos"]}
    np.random.set_state(numpy_state)
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_state(path: Path, state: dict[str, Any]) -> None:
    """Write ``state`` to ``path`` atomically (a kill during the write leaves the previous file)."""
    with atomic_open(path, "wb") as handle:
        torch.save(state, handle)


def load_state(path: Path) -> dict[str, Any]:
    """A state :func:`save_state` wrote; :class:`ResumeMismatch` for a file that is not one."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - a damaged or foreign file means: start again
        raise ResumeMismatch(f"{path} is not a readable resume state ({type(error).__name__}: {error})") from None
    if not isinstance(state, dict):
        raise ResumeMismatch(f"{path} is not a resume state (it holds a {type(state).__name__})")
    return state
