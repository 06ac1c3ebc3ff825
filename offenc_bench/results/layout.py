"""The run record on disk: its file names, when a run folder counts as finished, the suite folder's
manifest, and the atomic writes every record file goes through. ``run`` writes records with these and
``report`` reads them; neither stage's code is needed to read a record."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from offenc_bench.results.atomic import atomic_open
from offenc_bench.safe_io import SMALL_FILE_LIMIT, check_name, inside, read_text

RESULT_FILE = "result.json"
CURVES_FILE = "curves.csv"
#: Where an unfinished run keeps its resumable state (``TrainJob.state_file``), inside its folder; removed
#: once the run's result is written.
RESUME_FILE = "resume/state.pt"


def file_stem(name: str) -> str:
    """A plugin name as a file-name part: a class path's ``:`` (and anything else outside ``[\\w.-]``)
    becomes ``_``; installed names are unchanged, so their run ids are too."""
    return re.sub(r"[^\w.-]", "_", name)


#: ``OUT/<suite>/runs.txt``: the run ids of the suite as it was last run, one a line (written by ``run``).
MANIFEST_FILE = "runs.txt"


def current_run_dirs(folder: Path) -> list[Path]:
    """The runs of a suite output folder as last run: those ``runs.txt`` lists, or ``[folder]`` without one.

    A suite folder also keeps runs of earlier versions of the suite (other options or encoder weights);
    the manifest says which runs belong to the suite as it is now. Raises ``FileNotFoundError`` naming
    the manifest when a listed run has no directory.
    """
    manifest = Path(folder) / MANIFEST_FILE
    if not manifest.is_file():
        return [Path(folder)]
    names = [line.strip() for line in read_text(manifest, SMALL_FILE_LIMIT, "the run list").splitlines()
             if line.strip()]
    dirs = [inside(folder, Path(folder) / check_name(name, "run", str(manifest)), str(manifest)) for name in names]
    missing = [d.name for d in dirs if not d.is_dir()]
    if missing:
        raise FileNotFoundError(f"{manifest}: lists runs with no directory beside it: {', '.join(missing[:5])}; "
                                "rerun the suite into this folder, or delete the manifest to take every run")
    return dirs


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
