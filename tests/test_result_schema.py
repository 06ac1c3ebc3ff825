"""result.json schema v2: the packaged JSON Schema is current, edits and truncation are refused."""

from __future__ import annotations

import json

import pytest

from offenc_bench.contracts import EpisodeRecord
from offenc_bench.results.document import build_result, load_result, write_result
from offenc_bench.results.schema import canonical_digest, json_schema, packaged_schema


def document(**overrides):
    episodes = [EpisodeRecord(k, "31", -2.0 * k, 10 + k, k, 0) for k in range(6)]
    kwargs = dict(run_id="random-avg1d_s-s0-abc", config={
        "suite": "t", "encoder": {"name": "random"}, "head": {"name": "avg1d_s"}, "algorithm": {"name": "ppo"},
        "seed": 0, "env": {"name": "highway"}, "routes": {"file": "routes_training.xml", "ids": ["31"]}},
        encoder_shapes={"fmap": [64, 1, 1, 1], "proj": [64]}, feature_shape=[64], episodes=episodes,
        env_steps=100, iterations=2, wall_time_s=1.5)
    kwargs.update(overrides)
    return build_result(**kwargs), episodes


def test_the_packaged_json_schema_is_the_one_the_models_generate():
    # regenerate with: python -m offenc_bench.results.schema > offenc_bench/results/schemas/result-v2.schema.json
    assert packaged_schema() == json_schema()


def test_written_results_round_trip(tmp_path):
    result, episodes = document()
    write_result(tmp_path, result, episodes)
    assert load_result(tmp_path) == result
    assert result["digest"].startswith("sha256:") and len(result["digest"]) == 7 + 64


def test_the_digest_is_sha256_of_the_sorted_compact_json_without_the_digest():
    import hashlib

    # The canonical form, written out by hand: keys sorted, no spaces, UTF-8, the digest itself left out.
    text = '{"a":[1.5,"é"],"b":{"c":null,"d":true},"schema_version":2}'
    expected = "sha256:" + hashlib.sha256(text.encode("utf-8")).hexdigest()
    document = {"schema_version": 2, "b": {"d": True, "c": None}, "a": [1.5, "é"], "digest": "sha256:whatever"}
    assert canonical_digest(document) == expected
    assert canonical_digest({**document, "b": {"c": None, "d": False}}) != expected  # any value counts


def test_an_edited_result_is_refused_naming_the_file(tmp_path):
    result, episodes = document()
    write_result(tmp_path, result, episodes)
    data = json.loads((tmp_path / "result.json").read_text())
    data["summary"]["reward"] = 0.0  # a better score, typed in by hand
    (tmp_path / "result.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"result.json: its content does not match its digest"):
        load_result(tmp_path)


def test_a_truncated_result_is_refused(tmp_path):
    result, episodes = document()
    write_result(tmp_path, result, episodes)
    text = (tmp_path / "result.json").read_text()
    (tmp_path / "result.json").write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match=r"result.json: not valid JSON"):
        load_result(tmp_path)


def test_a_result_missing_a_field_is_refused_with_the_field(tmp_path):
    result, episodes = document()
    del result["records"]
    result["digest"] = canonical_digest(result)
    with pytest.raises(ValueError, match=r"not a valid result of schema version 2: records: Field required"):
        write_result(tmp_path, result, episodes)


def test_an_unknown_schema_version_is_refused(tmp_path):
    (tmp_path / "result.json").write_text(json.dumps({"schema_version": 7}))
    with pytest.raises(ValueError, match=r"schema_version=7; readable: 1, 2"):
        load_result(tmp_path)


def test_version_1_results_are_still_read(tmp_path):
    (tmp_path / "result.json").write_text(json.dumps({"schema_version": 1, "episodes": []}))
    assert load_result(tmp_path)["schema_version"] == 1
