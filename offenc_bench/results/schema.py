"""The ``result.json`` schema (version 2), as pydantic models; the JSON Schema file is generated from them.

Every result is validated against :class:`ResultDocument` when it is written and when it is read, and
carries a ``digest`` (SHA-256 of its canonical JSON without the digest), so a truncated, hand-edited or
corrupted file is refused with its name. The packaged ``schemas/result-v2.schema.json`` is what other
tools validate against; ``python -m offenc_bench.results.schema`` prints it (a test keeps the file in step).

Version history: 1 (issue 2-3: config, provenance, episodes, summary, probe); 2 adds the CARLA
leaderboard route ``records``, the ``evaluation`` block, ``provenance.suite_sha256`` and
``provenance.encoder_checkpoint``, and the ``digest``; the optional ``provenance.encoder_checkpoint_sha256``
came later within version 2 (files without it stay valid). Readers accept both versions
(:data:`READABLE_VERSIONS`).
"""

from __future__ import annotations

import hashlib
import json
from importlib import resources
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from offenc_bench.safe_io import SAFE_NAME

#: The version this code writes, and the versions it reads.
SCHEMA_VERSION = 2
READABLE_VERSIONS = (1, 2)

#: Where the JSON Schema of the written version lives inside the package.
SCHEMA_RESOURCE = "schemas/result-v2.schema.json"


class _Open(BaseModel):
    model_config = ConfigDict(extra="allow")


class _Closed(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Episode(_Closed):
    """One training episode (a row of ``curves.csv``)."""

    episode: int = Field(ge=0)
    route_id: str
    reward: float
    steps: int = Field(ge=0)
    lane_invasions: int = Field(ge=0)
    collisions: int = Field(ge=0)


class Scores(_Closed):
    score_route: float = Field(ge=0, le=100)
    score_penalty: float = Field(ge=0, le=1)
    score_composed: float = Field(ge=0, le=100)


class RouteRecord(_Closed):
    """A CARLA leaderboard 1.0 route record (see :mod:`offenc_bench.run.scoring.carla_scores`)."""

    index: int = Field(ge=0)
    route_id: str = Field(pattern=r"^RouteScenario_")
    repetition: int = Field(ge=0)
    status: Literal["Completed", "Failed - Agent collided", "Failed - Agent timed out"]
    infractions: dict[str, list[str]]
    scores: Scores
    meta: dict[str, Any]


class Evaluation(_Closed):
    """How the records were made, the per-episode event logs, and the leaderboard's global record."""

    rule: str
    settings: dict[str, Any]
    episodes: list[dict[str, Any]]
    global_record: dict[str, Any]


class Provenance(_Open):
    versions: dict[str, str]
    git_commit: str | None
    python: str
    platform: str
    torch_threads: int
    suite_sha256: str | None = None
    encoder_checkpoint: str | None = None
    # SHA-256 of the weights file the run was built from (None for encoders without weights); the id
    # above names how the weights were made (pretraining cache key), this one what they are.
    encoder_checkpoint_sha256: str | None = None


class Summary(_Open):
    rule: str
    episodes: int = Field(ge=0)
    reward: float
    steps: float
    lane_invasions: float
    collisions: float


class ResultDocument(_Closed):
    """``result.json``: one run of one suite entry (encoder x head x seed)."""

    schema_version: Literal[2]
    digest: str = Field(pattern=r"^sha256:[0-9a-f]{64}$")
    # names that become folder names: plain names only (offenc_bench.safe_io.SAFE_NAME), never a path
    run_id: str = Field(pattern=SAFE_NAME.pattern.join("^$"))
    suite: str = Field(pattern=SAFE_NAME.pattern.join("^$"))
    encoder: str
    head: str
    # The feature tap the head reads (HeadSpec.tap: fmap, proj, or state for the state control); absent in files written before it was
    # recorded, where readers fall back to the head's name (pro1d heads read proj).
    head_tap: Literal["fmap", "proj", "state"] | None = None
    # True for a control row (a suite's `controls:`, such as the `state` control): tables mark it and never
    # rank it. Absent (null) for entries; kept out of `config`, so it does not change run ids.
    control: bool | None = None
    # What the row does on the board (contracts.ROLES: entry, floor, baseline, reference, control), from the
    # suite's `roles:`; absent in files written before it was recorded, where readers take the default roles
    # (random the floor, e2e the baseline, the state control the reference). Kept out of `config`.
    role: Literal["entry", "floor", "baseline", "reference", "control"] | None = None
    # The suite's `exclude` rules ({encoder, head} name patterns) when it had any: the report leaves those
    # cells out of its completeness check. Kept out of `config`, so a rule does not change run ids.
    exclude: list[dict[str, str]] | None = None
    algorithm: str
    seed: int
    env: str
    routes: dict[str, Any]
    config: dict[str, Any]
    encoder_shapes: dict[str, list[int]]
    inference_backend: Literal["torch", "onnxruntime"]
    feature_shape: list[int]
    provenance: Provenance
    wall_time_s: float = Field(ge=0)
    env_steps: int = Field(ge=0)
    iterations: int = Field(ge=0)
    extra: dict[str, Any]
    probe: dict[str, Any] | None
    episodes: list[Episode]
    summary: Summary
    records: list[RouteRecord]
    evaluation: Evaluation | None


def canonical_digest(document: dict[str, Any]) -> str:
    """``sha256:<hex>`` of the document's canonical JSON (sorted keys, no whitespace), ``digest`` left out."""
    body = {k: v for k, v in document.items() if k != "digest"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=True)
    return "sha256:" + hashlib.sha256(text.encode("utf-8")).hexdigest()


def json_schema() -> dict[str, Any]:
    """The JSON Schema of :class:`ResultDocument` (what the packaged schema file holds)."""
    schema = ResultDocument.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["$id"] = "https://offenc-bench.org/schemas/result-v2.schema.json"
    return schema


def packaged_schema() -> dict[str, Any]:
    """The JSON Schema file shipped in the package."""
    return json.loads(resources.files("offenc_bench.results").joinpath(SCHEMA_RESOURCE).read_text(encoding="utf-8"))


if __name__ == "__main__":
    print(json.dumps(json_schema(), indent=2))
