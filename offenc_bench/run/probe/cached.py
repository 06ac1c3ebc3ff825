"""A run's linear probe and the probe's reference rows, cached under ``OUT/probes``: a frozen encoder is
the same for every head and seed of its entry, so its probe of a tap is computed once (under a file lock,
so parallel runs wait for it) and read by the others; the reference rows are shared by every run of one
corpus, probe settings, env and backbone width (:func:`reference_group`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from offenc_bench.content_key import content_key
from offenc_bench.data.frame_rate import env_frame_interval
from offenc_bench.locking import exclusive
from offenc_bench.plugins import PluginRegistry
from offenc_bench.results.checked_json import read_checked_json, write_checked_json
from offenc_bench.run.components import build_encoder, make_env_factory
from offenc_bench.run.identity import file_stem
from offenc_bench.suite.runs import RunSpec
from offenc_bench.suite.schema import PluginRef

#: Where frozen encoders' linear probes are cached (one per encoder entry, not per run).
PROBE_DIR = "probes"


def probe_encoder(spec: RunSpec, encoder: torch.nn.Module, trainable: bool, image_size: int,
                  cache: Path, frame_interval: float | None = None, tap: str = "fmap",
                  data: str | None = None, device: str | torch.device | None = None) -> dict[str, Any]:
    """The run's linear probe (:func:`offenc_bench.run.probe.linear.run_probe`) of ``tap``, the feature tap its head
    reads (a board of ``avg2d`` heads is not judged by a ``proj`` no head of it reads), on the corpus
    ``data`` (default the suite's ``probe.data``; the in-domain probe passes ``probe.in_domain``).

    A frozen encoder is the same for every head and seed of its entry, so its probe of a tap is computed
    once and cached in ``cache`` under a hash of the encoder entry, its checkpoint, the tap, the probe
    settings and rule, the corpus' fingerprint and the image size; an encoder the RL loss trained (``e2e``)
    is probed every run.
    The entry's ``references`` are the probe's two reference rows for this corpus, image size and width
    (:func:`offenc_bench.run.probe.references.cached_references`, cached in ``cache`` too). Clips take frames
    ``frame_interval`` seconds apart: the env's step, the RL frame stack's time scale.
    """
    from offenc_bench.data import open_source
    from offenc_bench.run.probe.diagnostics import VERSION as DIAGNOSTICS_VERSION
    from offenc_bench.run.probe.linear import PROBE_TARGETS, RESAMPLES, RIDGES, RULE, run_probe
    from offenc_bench.run.probe.references import cached_references, encoder_width

    data = data or spec.probe_data
    fingerprint = open_source(data).fingerprint()
    references = cached_references(data, spec.probe.clips, image_size,
                                   encoder_width(spec.encoder.options, encoder), cache, fingerprint,
                                   steps=spec.probe.supervised_steps, frame_interval=frame_interval,
                                   device=device)
    label = f"encoder {spec.encoder.name}"
    if trainable:
        probe = run_probe(encoder, data, spec.probe.clips, image_size, label=label,
                          frame_interval=frame_interval, targets=spec.probe.targets, taps=[tap])
        _warn_collapse(label, probe, references)
        return {**probe, "references": references}
    # what the encoder's probe depends on: not supervised_steps (that is the reference rows'), but the
    # probe's grid, targets and bootstrap, so a change to them is not served from an old cache file
    key = {"encoder": spec.encoder.identity(), "checkpoint": spec.checkpoint_id,
                      "probe": spec.probe.model_dump(exclude={"supervised_steps"}, exclude_none=True), "rule": RULE,
                      "ridges": list(RIDGES), "targets": list(PROBE_TARGETS), "resamples": RESAMPLES,
                      "data": fingerprint, "diagnostics": DIAGNOSTICS_VERSION,
                      "image_size": image_size, "frame_interval": frame_interval, "tap": tap}
    file = cache / f"{file_stem(spec.encoder.name)}-{tap}-{content_key(key, 12)}.json"
    cached = read_checked_json(file, "the cached probe")
    if cached is not None:
        return {**cached, "references": references}
    # the runs of one entry (other heads, seeds, shards) read this probe: one computes it, the others wait
    with exclusive(file, f"probe {file.name}"):
        cached = read_checked_json(file, "the cached probe")
        if cached is not None:
            return {**cached, "references": references}
        probe = run_probe(encoder, data, spec.probe.clips, image_size, label=label,
                          frame_interval=frame_interval, targets=spec.probe.targets, taps=[tap])
        if spec.checkpoint_id is not None:  # a checkpoint can collapse; an untrained encoder is the floor
            _warn_collapse(label, probe, references)
        write_checked_json(file, probe)
    return {**probe, "references": references}


def _warn_collapse(label: str, probe: dict[str, Any], references: dict[str, Any]) -> None:
    """One :class:`~offenc_bench.run.probe.linear.ProbeWarning` per feature tap whose diagnostics look collapsed
    (:func:`offenc_bench.results.diagnostics.collapse_warnings`), against the untrained backbone's."""
    import warnings

    from offenc_bench.results.diagnostics import collapse_warnings
    from offenc_bench.run.probe.linear import ProbeWarning

    untrained = (references.get("untrained") or {}).get("diagnostics")
    for line in collapse_warnings(probe.get("diagnostics") or {}, untrained):
        warnings.warn(f"{label} looks collapsed on {probe.get('data')}: {line}", ProbeWarning, stacklevel=2)


def reference_group(spec: RunSpec, registry: PluginRegistry | None = None) -> str | None:
    """Runs with one key read the same probe reference rows (:func:`prepare_probe_references`): one per
    corpus, probe settings, env and backbone width. None for a run without a probe or a control; an entry
    that names no ``width`` (a ``preset``) is built through ``registry`` to read it (None without one)."""
    if spec.probe is None or spec.control:
        return None
    width = spec.encoder.options.get("width")
    if not width:
        if registry is None:
            return None
        width = reference_width(registry, spec.encoder)
    return json.dumps({"probe": spec.probe.model_dump(), "data": spec.probe_data,
                       "width": width, "env": spec.env.model_dump()}, sort_keys=True)


def reference_width(registry: PluginRegistry, ref: PluginRef) -> int:
    """The width of the probe's reference backbone for an encoder entry: its ``width`` option, else the
    resolved width of its encoder built without weights (a ``preset``), else the references' default."""
    from offenc_bench.run.probe.references import encoder_width

    return encoder_width(ref.options, None if ref.options.get("width") else _built_for_width(registry, ref))


def _built_for_width(registry: PluginRegistry, ref: PluginRef) -> torch.nn.Module | None:
    """The entry's encoder built without weights (only its resolved options are read); None for an
    encoder that cannot be built that way (one that needs its checkpoint)."""
    try:
        return build_encoder(registry, ref)[1]
    except Exception:  # noqa: BLE001 - then the run computes its references itself, as before
        return None


def prepare_probe_references(spec: RunSpec, registry: PluginRegistry, out: Path,
                             device: str | torch.device | None = None) -> None:
    """Compute (or find) in ``out/probes`` the probe's reference rows that ``spec``'s run will read, so runs
    started in parallel (the Ray executor) find them cached instead of each training them; the supervised
    reference trains on ``device`` (the runs' device; default the CPU)."""
    from offenc_bench.data import open_source
    from offenc_bench.run.probe.references import cached_references, encoder_width

    env = make_env_factory(registry, spec)(0)
    try:
        image_size, interval = int(env.observation_space.shape[0]), env_frame_interval(env.metadata)
    finally:
        env.close()
    cached_references(spec.probe_data, spec.probe.clips, image_size, encoder_width(spec.encoder.options),
                      Path(out) / PROBE_DIR, open_source(spec.probe_data).fingerprint(),
                      steps=spec.probe.supervised_steps, frame_interval=interval, device=device)
