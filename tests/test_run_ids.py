"""The run ids of the shipped suites stay what they are: a run id is the hash of a run's resolved config,
so an id that moves orphans every published result of that suite (the boards resume and `submit` matches
by id). A change meant to move them updates the digests below in the same commit and says so."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from offenc_bench.content_key import content_key
from offenc_bench.plugins import get_registry
from offenc_bench.run.identity import run_id
from offenc_bench.suite.load import load_suite

REPO = Path(__file__).resolve().parents[1]
#: suite file -> (runs, the first 16 hex digits of the SHA-256 of its sorted run ids joined by spaces)
EXPECTED = {
    # 48 px and width 8 since 2026-12-24 (the test suite's time budget): every run id of it moved
    "suites/quick.yaml": (3, "6c1f40a6c51f9fc5"),
    "suites/encoder-board.yaml": (27, "1cff3a754a78a4cd"),
    "suites/head-board.yaml": (60, "8a2d811f9418302b"),
    "suites/paper.yaml": (120, "3f7c28726ea57551"),
    "suites/paper-cpu.yaml": (120, "349de34db70c4d20"),
    "suites/budget.yaml": (3, "b57c6f1f13f7af12"),
    "suites/budget-highway.yaml": (3, "9210a40644c3112f"),
    "offenc_bench/assets/verify/verify.yaml": (2, "5717577d2fbae196"),
}


@pytest.mark.parametrize("suite_file", sorted(EXPECTED))
def test_the_shipped_suites_keep_their_run_ids(suite_file):
    ids = sorted(run_id(spec) for spec in load_suite(REPO / suite_file, (), get_registry()).runs())
    assert (len(ids), hashlib.sha256(" ".join(ids).encode()).hexdigest()[:16]) == EXPECTED[suite_file]


def test_a_content_key_is_the_hash_of_canonical_json_and_moves_with_any_value():
    data = {"b": [1, 2.5, None], "a": {"x": "y"}}
    assert content_key(data, 10) == hashlib.sha256(b'{"a": {"x": "y"}, "b": [1, 2.5, null]}').hexdigest()[:10]
    assert content_key({"a": {"x": "y"}, "b": [1, 2.5, None]}, 10) == content_key(data, 10)  # key order
    assert content_key({**data, "b": [1, 2.5, 0]}, 10) != content_key(data, 10)
    with pytest.raises(ValueError, match="1 to 64 hex digits"):
        content_key(data, 0)
