"""Cache files that say when they are damaged: JSON written with the SHA-256 of its content beside it, so a
reader tells a file cut short or changed on disk from a good one, sets it aside and computes it again.

A probe and its reference rows are cached this way under ``OUT/probes``; a file written before the digest
existed (plain JSON) is read as it is.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

from offenc_bench.content_key import content_key
from offenc_bench.results.layout import write_json_atomic

#: The keys of a checked file: its content and that content's digest.
CONTENT, DIGEST = "content", "content_sha256"


class DamagedCacheWarning(UserWarning):
    """A cache file failed its check: it was set aside (``<name>.damaged``) and is computed again."""


def write_checked_json(path: Path, content: Any) -> None:
    """Write ``content`` to ``path`` atomically, with its digest."""
    write_json_atomic(path, {DIGEST: content_key(content, 64), CONTENT: content})


def read_checked_json(path: Path, what: str) -> Any | None:
    """The content of the cache file ``path`` (``what`` names it in the warning), or None when there is none
    or it is damaged (not JSON, or its digest does not match): then it is renamed ``<name>.damaged`` and a
    :class:`DamagedCacheWarning` says so, and the caller computes it again."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        if isinstance(data, dict) and DIGEST in data:
            if set(data) != {DIGEST, CONTENT} or data[DIGEST] != content_key(data[CONTENT], 64):
                raise ValueError("its content does not match its digest")
            return data[CONTENT]
        if not isinstance(data, dict):
            raise ValueError(f"it holds a JSON {type(data).__name__}, not an object")
        return data  # written before cache files carried a digest
    except (UnicodeDecodeError, ValueError) as err:
        aside = path.with_name(path.name + ".damaged")
        path.replace(aside)
        warnings.warn(f"{what} {path} is damaged ({err}): set aside as {aside.name}, computing it again",
                      DamagedCacheWarning, stacklevel=2)
        return None
