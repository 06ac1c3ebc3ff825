"""Atomic writes: a failed write leaves the old file and no temporary behind."""

import pytest

from offenc_bench.results.atomic import atomic_open


def test_success_replaces_and_failure_keeps_the_old_file(tmp_path):
    path = tmp_path / "sub" / "result.json"
    with atomic_open(path) as handle:
        handle.write("old")
    with pytest.raises(RuntimeError), atomic_open(path) as handle:
        handle.write("half-writ")
        raise RuntimeError("killed mid-write")
    assert path.read_text() == "old"
    assert [p.name for p in path.parent.iterdir()] == ["result.json"]
    with atomic_open(path, "wb") as handle:
        handle.write(b"\x00new")
    assert path.read_bytes() == b"\x00new"
