"""One content key for every cache and identity of the harness: a run's id, a checkpoint's cache file, a
probe's and its reference rows' cache files, a measured pipeline choice, a report's suite fingerprint.

Each is the SHA-256 of the data as canonical JSON (keys sorted, JSON's default separators; a value JSON
cannot hold is written as its ``str``), cut to a length that names its files readably. Keys computed before
this helper existed are the same: every caller hashed that same text.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any


def canonical_json(data: Any) -> str:
    """``data`` as the text its content key hashes."""
    return json.dumps(data, sort_keys=True, default=str)


def content_key(data: Any, length: int = 12) -> str:
    """The first ``length`` hex digits of the SHA-256 of :func:`canonical_json` of ``data``."""
    if not 1 <= length <= 64:
        raise ValueError(f"a content key has 1 to 64 hex digits, got {length}")
    return hashlib.sha256(canonical_json(data).encode()).hexdigest()[:length]
