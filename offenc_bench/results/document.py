"""The result files of one run: ``result.json`` (config, provenance, shapes, episodes, records) and ``curves.csv``.

``result.json`` (schema version 2, :mod:`offenc_bench.results.schema`; JSON Schema in the package at
``offenc_bench/results/schemas/result-v2.schema.json``) holds:

* ``schema_version``, ``digest`` (SHA-256 of the rest, so edits and truncation are detected), ``run_id``,
  ``suite``, ``encoder``, ``head``, ``algorithm``, ``seed``, ``env``, ``routes`` (file name and ids);
* ``config``: the fully resolved run config (algorithm defaults and evaluation settings included);
* ``encoder_shapes``: the feature-tap shapes found by one forward pass, and ``feature_shape``: the
  head's reduced input shape; ``inference_backend``: ``torch`` or ``onnxruntime`` (the frozen path used);
* ``provenance``: package versions, git commit of the code, python, platform, torch threads, the suite
  file's SHA-256 and the encoder checkpoint's identity;
* ``wall_time_s``, ``env_steps``, ``iterations``;
* ``episodes``: one ``{episode, route_id, reward, steps, lane_invasions, collisions}`` per finished
  training episode, in order;
* ``summary``: the last-``window`` episode means the leaderboard aggregates (the rule is written in);
* ``records``: CARLA leaderboard 1.0 route records of the evaluation episodes driven by the final
  policy (:mod:`offenc_bench.run.scoring.carla_scores`), and ``evaluation``: their settings, rule, per-episode event
  logs and the leaderboard 1.0 global record (mean scores and their sample std dev, infractions per km);
* ``probe``: with a suite ``probe:`` block, the encoder's held-out linear-probe R^2 per feature tap and
  target (lateral offset, heading error, gap ahead; see :mod:`offenc_bench.run.probe.linear`), else null.

Results of schema version 1 (no records, no digest) are still read.
"""

from __future__ import annotations

import csv
import functools
import importlib.metadata as md
import io
import json
import os
import platform
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from offenc_bench.contracts import EpisodeRecord
from offenc_bench.results.layout import CURVES_FILE, RESULT_FILE, write_atomic, write_json_atomic
from offenc_bench.results.schema import (
    READABLE_VERSIONS,
    SCHEMA_VERSION,
    Episode,
    ResultDocument,
    canonical_digest,
)
from offenc_bench.results.summary import LAST_WINDOW, last_window_means, run_window
from offenc_bench.safe_io import RESULT_LIMIT, read_text

CURVE_FIELDS = tuple(Episode.model_fields)  # curves.csv columns: the schema's episode fields, in order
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


_PINNED_COMMIT: list[str | None] = []


def pin_commit(commit: str | None) -> None:
    """Make :func:`process_commit` answer ``commit``: a Ray worker names the commit its driver started with
    (a worker's node may hold another checkout, or none)."""
    _PINNED_COMMIT[:] = [commit]


@functools.cache
def _first_commit() -> str | None:
    return git_commit()


def process_commit() -> str | None:
    """:func:`git_commit` when this process first asked: the code it imported, even if the checkout moves
    on while a long suite runs (or the commit :func:`pin_commit` set)."""
    return _PINNED_COMMIT[0] if _PINNED_COMMIT else _first_commit()


def provenance() -> dict[str, Any]:
    """Which code made a result and where: versions, commit, and the node (host, CPU, GPU, CUDA)."""
    import torch

    return {
        "versions": package_versions(),
        "git_commit": process_commit(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "torch_threads": torch.get_num_threads(),
        "node": node(),
    }


def node() -> dict[str, Any]:
    """The machine a result was computed on: host name, CPU model and cores, the GPUs torch sees (model
    names) and the CUDA version torch was built with (None on a CPU build)."""
    import socket

    import torch

    from offenc_bench.machine import cpu_model

    gpus = ([torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
            if torch.cuda.is_available() else [])
    return {"host": socket.gethostname(), "cpu": cpu_model(), "cores": os.cpu_count(), "gpus": gpus,
            "cuda": torch.version.cuda, "torch": torch.__version__}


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
    """Write ``curves.csv`` then ``result.json`` (last: its presence marks the run finished).

    The document is validated against the schema first, so a result that would not load is never written.
    """
    check_document(result, directory / RESULT_FILE)
    write_curves(directory, episodes)
    write_json_atomic(directory / RESULT_FILE, result)


def check_document(data: Any, file: Path | str) -> None:
    """Raise ``ValueError`` naming ``file`` unless ``data`` is a valid, untampered version-2 result."""
    try:
        ResultDocument.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "(document)"
        raise ValueError(f"{file}: not a valid result of schema version {SCHEMA_VERSION}: {where}: {first['msg']} "
                         f"({err.error_count()} problem(s))") from None
    if data["digest"] != canonical_digest(data):
        raise ValueError(f"{file}: its content does not match its digest: the file was edited or damaged "
                         "after it was written; rerun the run (delete its directory) or restore the file")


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
    records: Sequence[dict[str, Any]] = (),
    evaluation: dict[str, Any] | None = None,
    suite_sha256: str | None = None,
    encoder_checkpoint: str | None = None,
    encoder_checkpoint_sha256: str | None = None,
    head_tap: str | None = None,
    exclude: Sequence[dict[str, str]] = (),
    control: bool = False,
    role: str | None = None,
    resumed_from: dict[str, int] | None = None,
) -> dict[str, Any]:
    """Assemble the ``result.json`` document (see the module docstring for the fields), digest included;
    ``resumed_from`` (where an interrupted run continued) goes into the provenance."""
    document = {
        "schema_version": SCHEMA_VERSION,
        "run_id": run_id,
        "suite": config["suite"],
        "encoder": config["encoder"]["name"],
        "head": config["head"]["name"],
        "head_tap": head_tap,
        "exclude": [dict(rule) for rule in exclude] or None,
        "control": True if control else None,
        "role": role,
        "algorithm": config["algorithm"]["name"],
        "seed": config["seed"],
        "env": config["env"]["name"],
        "routes": config["routes"],
        "config": config,
        "encoder_shapes": encoder_shapes,
        "inference_backend": inference_backend,
        "feature_shape": list(feature_shape),
        "provenance": {**provenance(), "suite_sha256": suite_sha256, "encoder_checkpoint": encoder_checkpoint,
                       "encoder_checkpoint_sha256": encoder_checkpoint_sha256,
                       **({"resumed_from": resumed_from} if resumed_from else {})},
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
        "records": list(records),
        "evaluation": evaluation,
    }
    document["digest"] = canonical_digest(document)
    return document


def load_result(path: Path) -> dict[str, Any]:
    """Read one ``result.json`` (a file or its run directory); ``ValueError`` names a bad file."""
    file = path / RESULT_FILE if path.is_dir() else path
    try:
        data = json.loads(read_text(file, RESULT_LIMIT, "the result"))
    except OSError as err:
        raise ValueError(f"{file}: cannot read result ({err.strerror or err})") from None
    except (json.JSONDecodeError, RecursionError) as err:
        why = err if isinstance(err, json.JSONDecodeError) else "nested too deeply"
        raise ValueError(f"{file}: not valid JSON ({why}); the file is truncated or was edited") from None
    version = data.get("schema_version") if isinstance(data, dict) else None
    if version not in READABLE_VERSIONS:
        raise ValueError(
            f"{file}: not an offenc-bench result this version reads (schema_version={version!r}; readable: "
            f"{', '.join(map(str, READABLE_VERSIONS))})"
        )
    if version == SCHEMA_VERSION:
        check_document(data, file)
    return data


def find_results(root: Path) -> list[Path]:
    """Every ``result.json`` under ``root``, sorted."""
    return sorted(root.rglob(RESULT_FILE))
