"""Compare two results folders as the executors promise: the same run folders, curves byte for byte, and
result documents equal apart from timing and provenance fields."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

#: Fields that say when, how fast and by which process a run was made, not what it computed.
TIMING_AND_PROVENANCE = {"wall_time_s", "digest", "steps_per_s", "provenance", "pipeline_rates"}
#: Dotted paths that say where the inputs were on the machine that ran it (the Ray executor hands workers
#: absolute paths; the local executor keeps the suite's relative ones).
MACHINE_PATHS = {".probe.data"}


def _differences(a: Any, b: Any, where: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for key in sorted(set(a) | set(b))
                if key not in TIMING_AND_PROVENANCE and f"{where}.{key}" not in MACHINE_PATHS
                for d in _differences(a.get(key), b.get(key), f"{where}.{key}")]
    return [] if a == b else [f"{where}: {str(a)[:60]} vs {str(b)[:60]}"]


def run_folders(out: Path) -> dict[str, Path]:
    """``{suite/run id: folder}`` of every finished run under ``out``."""
    return {str(f.parent.relative_to(out)): f.parent for f in sorted(out.glob("*/*/result.json"))}


def same_results(a: Path, b: Path) -> list[str]:
    """What differs between two results folders (empty: the same runs computed the same numbers)."""
    runs_a, runs_b = run_folders(a), run_folders(b)
    if set(runs_a) != set(runs_b):
        return [f"runs differ: {sorted(set(runs_a) ^ set(runs_b))}"]
    found = []
    for name, folder in runs_a.items():
        other = runs_b[name]
        if (folder / "curves.csv").read_bytes() != (other / "curves.csv").read_bytes():
            found.append(f"{name}: curves.csv differs")
        found += [f"{name}{d}" for d in _differences(json.loads((folder / "result.json").read_text()),
                                                    json.loads((other / "result.json").read_text()))]
    return found
