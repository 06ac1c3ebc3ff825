"""Atomic file writes: readers see the old file or the whole new one, never a torn one.

Results, checkpoints and plots are written this way so that a run killed mid-write (time limit,
Ctrl-C, pre-emption) never leaves a file that looks finished but is not.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO


class OutputError(ValueError):
    """An output location that cannot be written; the message names the path, the reason and the fix."""


def check_output_folder(path: Path, flag: str = "--out") -> Path:
    """Make sure ``path`` is a folder this process can write into, or can be created as one, before any work
    starts. It is tried for real (the missing folders are made, a temporary file is written, then all of it
    is removed again), since permission bits say little (root, read-only mounts, /proc). Raises
    :class:`OutputError` naming the path, the reason and the fix."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{flag} {path}: is a file, not a folder; give a folder (it is created if missing)")
    made: list[Path] = []
    try:
        missing = [p for p in [path, *path.absolute().parents] if not p.exists()]
        for folder in reversed(missing):
            if folder.parent.exists() and not folder.parent.is_dir():
                raise OutputError(f"{flag} {path}: {folder.parent} is a file, so the folder cannot be created; "
                                  "choose another path")
            folder.mkdir()
            made.append(folder)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".write-check.", suffix=".tmp")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise OutputError(f"{flag} {path}: cannot write there ({err.strerror or err}); choose a folder you can "
                          "write to") from None
    finally:
        for folder in reversed(made):  # leave no trace: the command makes its folders when it writes
            folder.rmdir()
    return path


def check_output_file(path: Path, flag: str = "--out") -> Path:
    """Make sure the file ``path`` can be written (its folder writable, not itself a folder), before any work."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{flag} {path}: is a folder; give the file to write, e.g. {path / 'encoder.pt'}")
    check_output_folder(path.parent if str(path.parent) else Path("."), flag=f"{flag} {path}: its folder")
    return path


@contextmanager
def atomic_open(path: Path, mode: str = "w") -> Iterator[IO]:
    """Open a temporary file beside ``path`` (``mode`` "w" for text, "wb" for bytes); on success it is
    flushed, fsynced and renamed over ``path``; on any exception it is removed and ``path`` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        text = {"encoding": "utf-8", "newline": ""} if "b" not in mode else {}
        with os.fdopen(fd, mode, **text) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(err, OSError) and err.filename is None:  # a failed write names no file: name ours
            err.filename = str(path)
        raise


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through :func:`atomic_open`: no partial file ever exists."""
    with atomic_open(path, "wb") as handle:
        handle.write(data)
