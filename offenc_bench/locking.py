"""One process at a time: an exclusive file lock around work that several processes may start together.

Shards of one suite started at the same moment (``run --shard I/N``), or Ray tasks on nodes that share
``--out``, each find a corpus to render, a checkpoint to pretrain or a probe reference to compute. The
first takes the lock and does the work; the others wait for it, then find the work done. The lock is
``flock`` on a small file beside the output (the holder's pid and host inside, for the waiting message): the
kernel releases it when its holder dies, so an output whose lock is free and which is still incomplete
really was interrupted. ``flock`` works across the machines of an NFSv4 mount (Linux maps it to POSIX
locks there); on a platform without ``fcntl`` there is no lock and the work may be done twice.
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

try:
    import fcntl
except ImportError:  # not POSIX: no locking (documented above)
    fcntl = None  # type: ignore[assignment]


def _to_stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def lock_file(output: Path) -> Path:
    """The lock beside ``output`` (a file or folder): ``.<name>.lock`` in the same folder."""
    return output.parent / f".{output.name}.lock"


@contextlib.contextmanager
def _holding(output: Path, when_held: Callable[[str], None]) -> Iterator[bool]:
    """Hold the lock of ``output`` for the ``with`` block; when another process holds it first,
    ``when_held(holder)`` is called (it may raise) and then this process waits for the lock. Yields
    whether it waited. The holder's pid and host are written into the lock file for the next comer."""
    path = lock_file(Path(output))
    path.parent.mkdir(parents=True, exist_ok=True)
    if fcntl is None:
        yield False
        return
    with open(path, "a+", encoding="utf-8") as handle:
        waited = False
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            when_held(handle.read().strip() or "another process")
            fcntl.flock(handle, fcntl.LOCK_EX)
            waited = True
        handle.seek(0)
        handle.truncate()
        handle.write(f"process {os.getpid()} on {socket.gethostname()}\n")
        handle.flush()
        try:
            yield waited
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


@contextlib.contextmanager
def exclusive(output: Path, what: str, say: Callable[[str], None] | None = None) -> Iterator[bool]:
    """Hold the lock of ``output`` (see :func:`lock_file`) for the ``with`` block; yields whether another
    process held it first (then the caller should look again whether the work is still to do). ``say``
    gets one line when this process has to wait, naming ``what`` and the holder (default: stderr)."""
    def report(holder: str) -> None:
        (say or _to_stderr)(f"{what}: waiting for {holder}, which is making it")

    with _holding(output, report) as waited:
        yield waited


class OutputBusyError(RuntimeError):
    """Another live process holds the output this one was about to write (its pid and host in the message)."""


@contextlib.contextmanager
def held_alone(output: Path, what: str, fix: str) -> Iterator[None]:
    """Hold the lock of ``output`` for the ``with`` block, or raise :class:`OutputBusyError` at once when a
    live process holds it: two processes doing the same whole job on one output would overwrite each
    other's files. ``fix`` ends the message (what to do instead)."""
    def refuse(holder: str) -> None:
        raise OutputBusyError(f"{what}: {holder} is running it now; {fix}") from None

    with _holding(output, refuse):
        yield
