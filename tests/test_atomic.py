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


def test_ctrl_c_mid_write_leaves_the_old_file_and_no_temporary(tmp_path):
    # KeyboardInterrupt is a BaseException, not an Exception: the clean-up must catch it too.
    path = tmp_path / "result.json"
    path.write_text("old")
    with pytest.raises(KeyboardInterrupt), atomic_open(path) as handle:
        handle.write("half-writ")
        raise KeyboardInterrupt
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]


def test_the_temporary_file_lives_beside_the_target(tmp_path):
    # os.replace is atomic only within one file system: the temporary must be in the target's folder.
    path = tmp_path / "deep" / "result.json"
    with atomic_open(path) as handle:
        handle.write("x")
        [temporary] = list(path.parent.iterdir())
        assert temporary.name.startswith(".result.json.") and temporary.name.endswith(".tmp")
    assert [p.name for p in path.parent.iterdir()] == ["result.json"]


@pytest.mark.parametrize(("text", "finished"), [
    ('{"run_id": "r", "summary": {"reward": -2.0}}\n', True),
    ('{"run_id": "r", "summary": {"rew', False),  # torn mid-write (a copy, a full disk)
    ("", False),
])
def test_a_run_is_finished_only_with_a_whole_result_file(tmp_path, text, finished):
    from offenc_bench.run.identity import is_finished

    (tmp_path / "result.json").write_text(text)
    assert is_finished(tmp_path) is finished
    assert is_finished(tmp_path / "missing") is False
