"""The result files of one run: ``result.json`` (config, provenance, shapes, episodes) and ``curves.csv``.

``result.json`` (schema version 1) holds:

* ``schema_version``, ``run_id``, ``suite``, ``encoder``, ``head``, ``algorithm``, ``seed``, ``env``,
  ``routes`` (file name and ids);
* ``config``: the fully resolved run config (algorithm defaults included);
* ``encoder_shapes``: the feature-tap shapes found by one forward pass, and ``feature_shape``: the
  head's reduced input shape; ``inference_backend``: ``torch`` or ``onnxruntime`` (the frozen path used);
* ``provenance``: package versions, git commit of the code, python, platform, torch threads;
* ``wall_time_s``, ``env_steps``, ``iterations``;
* ``episodes``: one ``{episode, route_id, reward, steps, lane_invasions, collisions}`` per finished
  training episode, in order;
* ``summary``: the last-``window`` episode means the leaderboard aggregates (the rule is written in);
* ``probe``: with a suite ``probe:`` block, the encoder's held-out linear-probe R^2 per feature tap and
  target (lateral offset, heading error, gap ahead; see :mod:`offenc_bench.probe`), else null.
"""

from __future__ import annotations

import csv
import importlib.metadata as md
import io
import json
import platform
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from offenc_bench.contracts import EpisodeRecord
from offenc_bench.runs import CURVES_FILE, RESULT_FILE, write_atomic, write_json_atomic
from offenc_bench.stats import LAST_WINDOW, last_window_means, run_window

SCHEMA_VERSION = 1
CURVE_FIELDS = ("episode", "route_id", "reward", "steps", "lane_invasions", "collisions")
_PACKAGES = ("offenc-bench", "torch", "rsl-rl-lib", "gymnasium", "highway-env", "pybullet", "numpy", "onnxruntime")


def package_versions() -> dict[str, str]:
    """Installed versions of the packages that shape a result."""
    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = md.version(name)
        except md.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def git_commit(path: Path | None = None) -> str | None:
    """The commit of the source checkout (``+dirty`` when it has uncommitted changes), if any."""
    where = path or Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=where, capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{commit}+dirty" if dirty else commit


def provenance() -> dict[str, Any]:
    import torch

    return {
        "versions": package_versions(),
        "git_commit": git_commit(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "torch_threads": torch.get_num_threads(),
    }


def curves_csv(episodes: Sequence[EpisodeRecord]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CURVE_FIELDS, lineterminator="\n")
    writer.writeheader()
    for record in episodes:
        writer.writerow(record.as_dict())
    return buffer.getvalue()


def write_curves(directory: Path, episodes: Sequence[EpisodeRecord]) -> None:
    write_atomic(directory / CURVES_FILE, curves_csv(episodes))


def write_result(directory: Path, result: dict[str, Any], episodes: Sequence[EpisodeRecord]) -> None:
    """Write ``curves.csv`` then ``result.json`` (last: its presence marks the run finished)."""
    write_curves(directory, episodes)
    write_json_atomic(directory / RESULT_FILE, result)


def build_result(
    *,
    run_id: str,
    config: dict[str, Any],
    encoder_shapes: dict[str, list[int]],
    feature_shape: Sequence[int],
    episodes: Sequence[EpisodeRecord],
    env_steps: int,
    iterations: int,
    wall_time_s: float,
    extra: dict[str, Any] | None = None,
    probe: dict[str, Any] | None = None,
    inference_backend: str = "torch",
) -> dict[str, Any]:
    """Assemble the ``result.json`` document (see the module docstring for the fields)."""
    return {
        "schema_version": SCHEMA_VERSION,
        "run_id": run_id,
        "suite": config["suite"],
        "encoder": config["encoder"]["name"],
        "head": config["head"]["name"],
        "algorithm": config["algorithm"]["name"],
        "seed": config["seed"],
        "env": config["env"]["name"],
        "routes": config["routes"],
        "config": config,
        "encoder_shapes": encoder_shapes,
        "inference_backend": inference_backend,
        "feature_shape": list(feature_shape),
        "provenance": provenance(),
        "wall_time_s": round(wall_time_s, 3),
        "env_steps": env_steps,
        "iterations": iterations,
        "extra": extra or {},
        "probe": probe,
        "episodes": [record.as_dict() for record in episodes],
        "summary": {
            "rule": f"mean over the last {LAST_WINDOW} training episodes (a third of them if fewer than "
                    f"{3 * LAST_WINDOW})",
            **last_window_means([r.as_dict() for r in episodes], run_window(len(episodes))),
        },
    }


def load_result(path: Path) -> dict[str, Any]:
    """Read one ``result.json`` (a file or its run directory); ``ValueError`` names a bad file."""
    file = path / RESULT_FILE if path.is_dir() else path
    try:
        data = json.loads(file.read_text(encoding="utf-8"))
    except OSError as err:
        raise ValueError(f"{file}: cannot read result ({err.strerror or err})") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"{file}: not valid JSON ({err}); the file is truncated or was edited") from None
    if not isinstance(data, dict) or data.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(
            f"{file}: not an offenc-bench result of schema version {SCHEMA_VERSION} "
            f"(schema_version={data.get('schema_version') if isinstance(data, dict) else None!r})"
        )
    return data


def find_results(root: Path) -> list[Path]:
    """Every ``result.json`` under ``root``, sorted."""
    return sorted(root.rglob(RESULT_FILE))
