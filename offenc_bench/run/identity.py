"""Run identity: content-hashed run ids and run directories (the record's files: :mod:`offenc_bench.results.layout`)."""

from __future__ import annotations

from pathlib import Path

from offenc_bench.content_key import content_key
from offenc_bench.results.layout import (  # noqa: F401 - the record's names, re-exported for run/'s callers
    CURVES_FILE,
    MANIFEST_FILE,
    RESULT_FILE,
    RESUME_FILE,
    current_run_dirs,
    file_stem,
    is_finished,
    write_atomic,
    write_json_atomic,
)
from offenc_bench.suite.runs import RunSpec


def run_id(spec: RunSpec) -> str:
    """``<encoder>-<head>-s<seed>-<hash>``: readable, and unique for the resolved config.

    The hash covers everything that determines the outcome, so changing any option gives a new run
    while a rerun of the same suite finds and skips the runs it already finished.
    """
    digest = content_key(spec.resolved_config(), 10)
    return f"{file_stem(spec.encoder.name)}-{file_stem(spec.head.name)}-s{spec.seed}-{digest}"


def run_dir(out: Path, spec: RunSpec) -> Path:
    """``OUT/<suite>/<run id>``."""
    return out / spec.suite / run_id(spec)
