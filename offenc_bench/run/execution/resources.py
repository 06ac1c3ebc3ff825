"""What one run asks of a machine: the suite's ``resources`` block, the CLI's overrides, torch threads."""

from __future__ import annotations

from offenc_bench.suite.runs import Suite
from offenc_bench.suite.schema import ResourcesConfig


def run_resources(suite: Suite, cpus: float | None = None, gpus: float | None = None) -> ResourcesConfig:
    """The suite's ``resources`` (defaults 1 CPU, no GPU) with ``--cpus-per-run``/``--gpus-per-run`` on top."""
    declared = suite.config.resources or ResourcesConfig()
    return declared.model_copy(update={"cpus": declared.cpus if cpus is None else cpus,
                                       "gpus": declared.gpus if gpus is None else gpus})


def torch_threads(resources: ResourcesConfig) -> int:
    """torch CPU threads for a run that holds ``resources.cpus`` cores (at least one)."""
    return max(1, int(resources.cpus))
