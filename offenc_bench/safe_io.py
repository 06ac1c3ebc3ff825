"""Reading files from people we do not know: only regular files, never more than a stated size, and names
that stay names. Suites, route files, result files, shard files and run lists all come through here, so a
FIFO cannot hang a command, a huge file cannot fill memory, and a name cannot climb out of its folder.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path

#: A name that is only a name (a run id, a suite, a submission, a run listed in a manifest): letters,
#: digits, ``-``, ``_`` and ``.``, not starting with ``.`` (so never ``..``), at most 200 characters.
SAFE_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,199}")
SAFE_NAME_RULE = "letters, digits, '-', '_' and '.', not starting with '.', at most 200 characters"

#: Size limits of the files we parse (bytes), stated in the error a larger file gets.
MiB = 1 << 20
SUITE_LIMIT = 1 * MiB
ROUTE_FILE_LIMIT = 32 * MiB
RESULT_LIMIT = 256 * MiB
SMALL_FILE_LIMIT = 4 * MiB  # shard files, run lists, references, cache files


class UnsafeInputError(ValueError):
    """An input refused before it is parsed: not a regular file, too large, or a name that is a path."""


def read_bytes(path: Path, limit: int, what: str) -> bytes:
    """The bytes of the regular file ``path`` (``what`` it is, for the message), at most ``limit`` of them.

    A FIFO, a device or a socket is refused without blocking (opened non-blocking, checked by ``fstat``), as
    is a file over ``limit``; ``OSError`` (a missing file, no permission) passes through for the caller's
    own message."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            kind = ("a FIFO" if stat.S_ISFIFO(info.st_mode) else "a folder" if stat.S_ISDIR(info.st_mode)
                    else "a device or socket")
            raise UnsafeInputError(f"{path}: {what} is {kind}, not a regular file; give the file itself")
        if info.st_size > limit:
            raise UnsafeInputError(f"{path}: {what} is {info.st_size:,} bytes, over the limit of {limit:,}; "
                                   "this is not a file offenc-bench wrote (or it holds far more than one)")
        with os.fdopen(fd, "rb", closefd=False) as handle:
            data = handle.read(limit + 1)
        if len(data) > limit:  # it grew while we read
            raise UnsafeInputError(f"{path}: {what} is over the limit of {limit:,} bytes")
        return data
    finally:
        os.close(fd)


def read_text(path: Path, limit: int, what: str) -> str:
    """:func:`read_bytes` decoded as UTF-8; invalid UTF-8 is an :class:`UnsafeInputError` naming the file."""
    data = read_bytes(path, limit, what)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise UnsafeInputError(f"{path}: {what} is not UTF-8 text (byte {err.start}); give the file as "
                               "offenc-bench wrote it") from None


def check_name(value: object, what: str, where: str) -> str:
    """``value`` if it is a plain name (:data:`SAFE_NAME`), else :class:`UnsafeInputError` naming ``where``
    (the file or field it came from) and ``what`` it names."""
    if not isinstance(value, str) or not SAFE_NAME.fullmatch(value):
        raise UnsafeInputError(f"{where}: {what} {value!r} is not a plain name ({SAFE_NAME_RULE})")
    return value


def inside(root: Path, path: Path, where: str) -> Path:
    """``path`` if it resolves (symlinks included) to a place inside ``root``, else :class:`UnsafeInputError`."""
    resolved, base = Path(path).resolve(), Path(root).resolve()
    if resolved != base and base not in resolved.parents:
        raise UnsafeInputError(f"{where}: {path} lies outside {root}; a name there may not leave its folder")
    return Path(path)
