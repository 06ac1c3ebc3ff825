"""Shards: ``run SUITE --shard I/N`` runs the I-th of N deterministic slices of a suite (for SLURM arrays).

The slice is round-robin over the suite's run order (:meth:`~offenc_bench.suite.runs.Suite.runs`: the controls,
then encoders x heads x seeds), so every shard gets a mix of encoders and the shards take about equally
long. A shard pretrains only the checkpoints its own runs need. It writes ``OUT/<suite>/shard-I-of-N.json``
(the suite, I, N and the run ids of its slice) instead of ``runs.txt``, so shards may share one output
folder or each have its own.

``offenc-bench report`` over shard folders checks their shard files before it merges them: every index
1..N of a suite present exactly once, no run in two shards, every listed run finished. It refuses gaps and
overlaps, naming them (``--allow-mixed`` reports what there is and writes the gaps into the report).
"""

from __future__ import annotations

import json
import re
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from offenc_bench.results.layout import RESULT_FILE, write_json_atomic
from offenc_bench.safe_io import SMALL_FILE_LIMIT, check_name, inside, read_text

T = TypeVar("T")

#: ``OUT/<suite>/shard-<I>-of-<N>.json``.
SHARD_PATTERN = "shard-{index}-of-{count}.json"
_SHARD_FILE = re.compile(r"^shard-(\d+)-of-(\d+)\.json$")


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` -> ``(I, N)`` with ``1 <= I <= N``; ``ValueError`` says what is allowed."""
    match = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if not match:
        raise ValueError(f"--shard must be I/N (for example 2/8: the second of 8 slices), got {text!r}")
    index, count = int(match.group(1)), int(match.group(2))
    if count < 1 or not 1 <= index <= count:
        raise ValueError(f"--shard {text}: I must be between 1 and N (N >= 1), got I={index}, N={count}")
    return index, count


def shard_slice(items: Sequence[T], index: int, count: int) -> list[T]:
    """The ``index``-th (1-based) of ``count`` round-robin slices of ``items``."""
    return list(items[index - 1 :: count])


def write_shard_file(folder: Path, suite: str, index: int, count: int, run_ids: Sequence[str], total: int) -> Path:
    """Record which runs shard ``index`` of ``count`` holds (``total``: the suite's runs in all shards)."""
    path = Path(folder) / SHARD_PATTERN.format(index=index, count=count)
    write_json_atomic(path, {"suite": suite, "shard": index, "of": count, "runs": list(run_ids),
                             "suite_runs": total})
    return path


@dataclass(frozen=True)
class ShardProblem:
    """A gap or an overlap among shard folders, in words."""

    kind: str  # "gap" or "overlap"
    message: str


def find_shard_files(paths: Iterable[Path]) -> list[Path]:
    """Every ``shard-I-of-N.json`` under ``paths`` (directories searched recursively)."""
    found: list[Path] = []
    for path in map(Path, paths):
        if path.is_dir():
            found += [f for f in path.rglob("shard-*-of-*.json") if _SHARD_FILE.match(f.name)]
    return sorted(set(found))


#: At most this many shards in one split (a shard file claiming more is not one ``run --shard`` wrote).
MAX_SHARDS = 100_000


def read_shard_file(file: Path) -> dict[str, Any]:
    """A shard file's content, checked before anything uses it: a small regular file, ``shard`` and ``of``
    integers with ``1 <= shard <= of <= MAX_SHARDS``, and ``runs`` plain names (no path may climb out of
    the shard file's folder). ``ValueError`` says what is wrong."""
    data = json.loads(read_text(file, SMALL_FILE_LIMIT, "the shard file"))
    if not isinstance(data, dict):
        raise ValueError("not a JSON object")
    shard, count = data.get("shard"), data.get("of")
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (shard, count)) or not 1 <= shard <= count <= MAX_SHARDS:
        raise ValueError(f"shard {shard!r} of {count!r}: want integers 1 <= shard <= of <= {MAX_SHARDS:,}")
    if not isinstance(data.get("runs"), list):
        raise ValueError("runs is not a list")
    for run in data["runs"]:
        inside(file.parent, file.parent / check_name(run, "run", str(file)), str(file))
    return data


def check_shards(paths: Iterable[Path]) -> list[ShardProblem]:
    """Gaps and overlaps among the shard files under ``paths`` (none when there are no shard files)."""
    files = find_shard_files(paths)
    by_suite: dict[tuple[str, int], list[tuple[Path, dict[str, Any]]]] = defaultdict(list)
    problems: list[ShardProblem] = []
    for file in files:
        try:
            data = read_shard_file(file)
            key = (str(data["suite"]), int(data["of"]))
        except (OSError, ValueError, KeyError, TypeError) as err:
            problems.append(ShardProblem("gap", f"{file}: not a readable shard file ({err}); rerun that shard"))
            continue
        by_suite[key].append((file, data))
    for (suite, count), shards in sorted(by_suite.items()):
        seen: dict[int, Path] = {}
        owner: dict[str, Path] = {}
        for file, data in shards:
            index = int(data["shard"])
            if index in seen:
                problems.append(ShardProblem("overlap", f"suite {suite!r}: shard {index}/{count} appears twice: "
                                                        f"{seen[index]} and {file} (keep one)"))
                continue
            seen[index] = file
            for run in data["runs"]:
                if run in owner:
                    problems.append(ShardProblem("overlap", f"suite {suite!r}: run {run} is in two shards: "
                                                            f"{owner[run]} and {file}"))
                owner[run] = file
                if not (file.parent / run / RESULT_FILE).is_file():
                    problems.append(ShardProblem("gap", f"suite {suite!r}: shard {index}/{count} ({file}) lists "
                                                        f"run {run}, which has no {RESULT_FILE}: that shard did "
                                                        "not finish; rerun it with the same --shard"))
        missing = [i for i in range(1, count + 1) if i not in seen]
        if missing:
            problems.append(ShardProblem("gap", f"suite {suite!r}: shard(s) {', '.join(f'{i}/{count}' for i in missing)} "
                                                "missing (no shard file among the folders given); run them with "
                                                "`offenc-bench run SUITE --shard I/N` and pass their folders"))
    counts = defaultdict(set)
    for suite, count in by_suite:
        counts[suite].add(count)
    for suite, values in sorted(counts.items()):
        if len(values) > 1:
            problems.append(ShardProblem("overlap", f"suite {suite!r}: shards of different splits "
                                                    f"({', '.join(f'N={n}' for n in sorted(values))}) cover the same "
                                                    "runs; report the shards of one split"))
    return problems


def shard_run_dirs(paths: Iterable[Path]) -> list[Path] | None:
    """The run directories the shard files under ``paths`` list, or None when there are none."""
    files = find_shard_files(paths)
    if not files:
        return None
    dirs = []
    for file in files:
        try:
            dirs += [file.parent / run for run in read_shard_file(file)["runs"]]
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return [d for d in dirs if (d / RESULT_FILE).is_file()]
