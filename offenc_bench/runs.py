"""Run identity and storage: content-hashed run ids, run directories, atomic writes, resume checks."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from offenc_bench.atomic import atomic_open
from offenc_bench.suite import RunSpec

RESULT_FILE = "result.json"
CURVES_FILE = "curves.csv"


def run_id(spec: RunSpec) -> str:
    """``<encoder>-<head>-s<seed>-<hash>``: readable, and unique for the resolved config.

    The hash covers everything that determines the outcome, so changing any option gives a new run
    while a rerun of the same suite finds and skips the runs it already finished.
    """
    digest = hashlib.sha256(json.dumps(spec.resolved_config(), sort_keys=True).encode()).hexdigest()[:10]
    return f"{spec.encoder.name}-{spec.head.name}-s{spec.seed}-{digest}"


def run_dir(out: Path, spec: RunSpec) -> Path:
    """``OUT/<suite>/<run id>``."""
    return out / spec.suite / run_id(spec)


def is_finished(directory: Path) -> bool:
    """A run is finished once its ``result.json`` exists and parses (it is written last, atomically)."""
    try:
        json.loads((directory / RESULT_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return True


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so readers see the old file or the whole new one, never a torn one."""
    with atomic_open(path, "w") as handle:
        handle.write(text)


def write_json_atomic(path: Path, data: Any) -> None:
    write_atomic(path, json.dumps(data, indent=2, sort_keys=False) + "\n")
