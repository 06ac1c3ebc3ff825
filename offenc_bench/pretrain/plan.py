"""A pretraining planned before it runs: :class:`PretrainPlan` (the scheme, the data source, the loop
settings and the identity whose hash names the checkpoint), :func:`plan_pretraining` and
:func:`check_pretrain_options` (a suite's blocks checked before any work), and :func:`run_plan`, which
trains a plan into its cache file unless another process holds or has finished it."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console

from offenc_bench.console import log_console
from offenc_bench.contracts import EncoderSpec
from offenc_bench.locking import exclusive
from offenc_bench.pretrain.checkpoints import identity, identity_key
from offenc_bench.pretrain.config import (
    LoopConfig,
    OptionError,
    augment_config,
    run_config,
    scheme_of,
    split_settings,
)
from offenc_bench.pretrain.history import StepCallback
from offenc_bench.pretrain.loop import StateCallback, loader_seed, pretrain


@dataclass(frozen=True)
class PretrainPlan:
    """A pretraining run on a data folder, resolved but not started: what it would write and why.

    Attributes:
        spec: the encoder (with its scheme).
        data: the data folder or file.
        encoder_options: the build options as given (``spec.build(**encoder_options)``).
        config: the loop and data options.
        scheme_options: the resolved scheme options.
        loader_options: the keyword arguments for ``make_loader`` besides the source and seed.
        data_config: what the checkpoint records about the data (path, resolved augmentation).
        fingerprint: the data source's fingerprint.
        identity: what determines the weights (:func:`~offenc_bench.pretrain.checkpoints.identity`); ``key`` is its
            hash.
        source: the opened ``VideoSource`` (probed once; the loader reuses it).
    """

    spec: EncoderSpec
    data: Path
    encoder_options: dict[str, Any]
    config: LoopConfig
    scheme_options: dict[str, Any]
    loader_options: dict[str, Any]
    data_config: dict[str, Any]
    fingerprint: str
    identity: dict[str, Any]
    source: Any

    @property
    def key(self) -> str:
        return identity_key(self.identity)


def check_pretrain_options(
    spec: EncoderSpec,
    encoder_options: Mapping[str, Any],
    settings: Mapping[str, Any],
    device: str | None = None,
) -> tuple[LoopConfig, dict[str, Any], dict[str, Any]]:
    """Check a pretraining block's options without its data: loop and scheme options, encoder options.

    The encoder and the objective are built once, so option values the plugin rejects fail here.
    Returns the loop config, the resolved scheme options and the encoder's resolved build options.

    Raises:
        OptionError: a bad loop or scheme option (``err.key`` names it).
        ValueError, TypeError: encoder options the plugin rejects.
    """
    cfg, options = split_settings(spec, settings)
    if device is not None:
        cfg = dataclasses.replace(cfg, device=device)
    scheme = scheme_of(spec)
    if scheme.sampling == "sequence" and "blocks" not in options:
        # The sequence sampler's N is the scheme's to choose (DPC's `blocks`): predicting k future blocks
        # needs more than k of them.
        raise ValueError(f"scheme {spec.name!r} samples sequences but has no 'blocks' option to size them")
    encoder = spec.build(**encoder_options)
    resolved = dict(getattr(encoder, "options", None) or encoder_options)
    try:
        scheme.build_objective(encoder, options)  # the objective checks its options' values
    except (ValueError, TypeError) as err:
        # point at the option the message quotes, if any, so a suite error lands on its line
        key = next((k for k in options if repr(k) in str(err)), "")
        raise OptionError(key, f"{spec.name} scheme: {err}") from None
    return cfg, options, resolved


def plan_pretraining(
    spec: EncoderSpec,
    data: str | Path,
    encoder_options: Mapping[str, Any],
    settings: Mapping[str, Any],
    device: str | None = None,
) -> PretrainPlan:
    """Validate everything a run on ``data`` needs, open the source, and compute the run's identity.

    Options are checked first (:func:`check_pretrain_options`), then the data against the sampling.

    Raises:
        OptionError: a bad loop or scheme option (``err.key`` names it; ``"data"`` when the folder is
            missing, holds no readable video, or does not fit the split / sampling).
        ValueError, TypeError: encoder options the plugin rejects.
    """
    from offenc_bench.data import make_loader, open_source
    from offenc_bench.data.frame_rate import clip_stride

    cfg, options, resolved = check_pretrain_options(spec, encoder_options, settings, device)
    scheme = scheme_of(spec)
    augment = augment_config(cfg, scheme.augment)
    try:
        source = open_source(data)
    except (FileNotFoundError, ValueError) as err:
        raise OptionError("data", f"pretraining data {str(data)!r}: {err}") from None
    try:
        stride = clip_stride(source, cfg.frame_interval, cfg.stride)
    except ValueError as err:
        raise OptionError("stride" if cfg.stride is not None else "frame_interval", str(err)) from None
    loader_options: dict[str, Any] = {
        "image_size": cfg.image_size, "frames": cfg.frames, "stride": stride, "batch_size": cfg.batch_size,
        "num_workers": cfg.num_workers, "augment": augment, "hflip": scheme.hflip,
        "split": None if cfg.split == "all" else cfg.split, "min_gap": cfg.min_gap, "max_gap": cfg.max_gap,
    }
    if scheme.sampling == "sequence":
        loader_options["blocks"] = options["blocks"]
    if scheme.targets:
        loader_options["targets"] = True
    try:
        # make_loader checks the split and the sampling options against the source; it starts no worker
        make_loader(source, scheme.sampling, seed=cfg.seed, **loader_options)
    except (FileNotFoundError, ValueError) as err:
        raise OptionError("data", f"pretraining data {str(data)!r}: {err}") from None
    # the stride actually used (derived from the frame interval and the videos' fps) names the weights too
    data_config = {"data": str(Path(data)), "augment": augment.as_dict(), "stride": stride}
    fingerprint = source.fingerprint()
    ident = identity(spec.name, resolved, options, run_config(cfg, scheme, data_config), fingerprint)
    return PretrainPlan(spec, Path(data), dict(encoder_options), cfg, options, loader_options, data_config,
                        fingerprint, ident, source)


def run_plan(
    plan: PretrainPlan, out: str | Path, resume: bool = True, *, console: Console | None = None,
    progress: bool = True, on_step: StepCallback | None = None, on_state: StateCallback | None = None,
) -> Path:
    """Train ``plan`` into ``out`` with the data loader of :mod:`offenc_bench.data` (see :func:`pretrain`).

    The loader is made only if steps remain; a resumed run gets a loader seeded by :func:`loader_seed`.
    The checkpoint's lock (:func:`offenc_bench.locking.exclusive`) is held meanwhile, so a second process
    asking for the same checkpoint (a shard, a Ray task) waits, then finds it trained and returns.
    """
    from offenc_bench.data import make_loader

    scheme = scheme_of(plan.spec)

    def batches(start: int) -> Iterator[Mapping[str, Any]]:
        seed = loader_seed(plan.config.seed, start)
        return iter(make_loader(plan.source, scheme.sampling, seed=seed, **plan.loader_options))

    say = (console or log_console()).print
    with exclusive(Path(out), f"checkpoint {out}", lambda line: say(line, highlight=False)) as waited:
        if waited and resume and Path(out).exists():
            say(f"checkpoint {out}: trained by that process meanwhile; using it", highlight=False)
        return pretrain(plan.spec, plan.encoder_options, plan.scheme_options, plan.config, batches, out,
                        resume, data_fingerprint=plan.fingerprint, data_config=plan.data_config,
                        console=console, progress=progress, on_step=on_step, on_state=on_state)


def pretrain_from_data(
    spec: EncoderSpec,
    data: str | Path,
    encoder_options: Mapping[str, Any],
    settings: Mapping[str, Any],
    out: str | Path,
    *,
    resume: bool = True,
    device: str | None = None,
    console: Console | None = None,
    progress: bool = True,
) -> Path:
    """Pretrain ``spec`` on the videos in ``data`` into ``out``: :func:`plan_pretraining` + :func:`run_plan`.

    ``settings`` is a flat mapping of loop options (:data:`~offenc_bench.pretrain.config.LOOP_FIELDS`) and scheme options, as in a
    suite's ``pretrain:`` block; ``device`` overrides the ``device`` loop option.
    """
    plan = plan_pretraining(spec, data, encoder_options, settings, device)
    return run_plan(plan, out, resume, console=console, progress=progress)
