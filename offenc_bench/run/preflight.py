"""``check_suite``: build the env once, every encoder and every head on every encoder's features, and
check every checkpoint, pretrain block, corpus and probe folder before any training starts, so a bad
option fails in seconds with the suite line that caused it (``validate`` and ``run`` both call it)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from offenc_bench.contracts import HeadSpec
from offenc_bench.data.frame_rate import clip_stride, frame_stride
from offenc_bench.plugins import PluginRegistry
from offenc_bench.pretrain.checkpoints import CheckpointError
from offenc_bench.pretrain.plan import PretrainPlan
from offenc_bench.run.components import (
    MissingTapError,
    build_encoder,
    job_options,
    make_env_factory,
    probe_shapes,
    reduced_shape,
    remember_frame_interval,
    suite_frame_interval,
)
from offenc_bench.run.pretraining import checkpoint_file, plan_suite_pretraining, pretrain_summary
from offenc_bench.suite.corpus import corpus_loc, is_pending_data
from offenc_bench.suite.runs import RunSpec, Suite


def _reads_state(suite: Suite, registry: PluginRegistry) -> bool:
    """Whether some encoder or control of the suite reads the env's ``driving_state``."""
    refs = [*suite.config.encoders, *(c.encoder for c in suite.config.controls)]
    return any(registry.get("encoder", ref.name).observation == "state" for ref in refs)


def _validate_algorithm_options(suite: Suite, spec: RunSpec, validate: Callable[[dict[str, Any]], Any]) -> None:
    """Check the options exactly as the runs will pass them (``TrainJob.options``): the suite's alone, then
    each head's with its ``head_options`` rules over them; a failure is blamed on the first rule that,
    added in order, makes the head's options fail."""
    def check(options_of: RunSpec) -> str | None:
        try:
            validate(job_options(options_of))
        except (ValueError, TypeError) as err:
            return str(err)
        return None

    problem = check(dataclasses.replace(spec, head_algorithm_options={}))
    if problem is not None:
        raise suite.error(("algorithm", "options"), problem)
    rules = suite.config.algorithm.head_options
    heads = dict.fromkeys(run.head.name for run in suite.runs())
    for head in heads:
        options: dict[str, Any] = {}
        for i, rule in enumerate(rules):
            if not rule.matches(head):
                continue
            options = {**options, **rule.options}
            problem = check(dataclasses.replace(spec, head_algorithm_options=options))
            if problem is not None:
                raise suite.error(("algorithm", "head_options", i, "options"), f"for head {head!r}: {problem}")


def check_suite(
    suite: Suite, registry: PluginRegistry, plans: dict[int, PretrainPlan] | None = None
) -> dict[str, Any]:
    """Build the env once, every encoder and every head on every encoder's features.

    Each encoder's ``checkpoint`` must exist and load; each ``pretrain`` block is planned (``plans``
    from :func:`plan_suite_pretraining`, made here when not given): options, data folder, objective.

    Returns what it found (frame shape, per-encoder shapes, per-pair feature shapes, each pretrain
    block's data and cache file) and raises the suite's :class:`~offenc_bench.suite.errors.SuiteError` naming
    the field of the first problem.
    """
    spec = suite.runs()[0]
    try:
        env = make_env_factory(registry, spec)(0)
        try:
            frame_shape = tuple(env.observation_space.shape)
            remember_frame_interval(suite, env)  # built anyway: no second env just to ask its step
            if _reads_state(suite, registry) and "driving_state" not in env.reset(seed=0)[1]:
                raise ValueError(f"env {suite.config.env.name!r} gives no info['driving_state'], which the state "
                                 "control reads (see offenc_bench.contracts.STATE_KEYS); drop the control")
        finally:
            env.close()
    except (ValueError, TypeError) as err:
        raise suite.error(("env", "options"), str(err)) from None
    interval = suite_frame_interval(suite, registry)
    for index, corpus in enumerate(suite.config.corpora):  # corpora `run` renders: frames on the env's time scale
        loc = corpus_loc(suite, index, "fps")
        try:
            frame_stride(corpus.fps, interval, f"the corpus ({corpus.fps} fps) for env {suite.config.env.name!r} "
                                               f"(one step every {interval:g} s)")
        except ValueError as err:
            raise suite.error(loc, str(err)) from None
        if corpus.in_domain:  # the RL env's own frames: its frame size, one frame per env step
            at = loc[:-1]
            if abs(corpus.fps * interval - 1.0) > 1e-9:
                raise suite.error((*at, "fps"), f"an in_domain corpus records one frame per env step: fps must "
                                                f"be {1 / interval:g} (the env steps every {interval:g} s)")
            if corpus.image_size != frame_shape[0]:
                raise suite.error((*at, "image_size"), f"an in_domain corpus records the env's own frames: "
                                                       f"image_size must be {frame_shape[0]}, the env's")
    algorithm = registry.get("algorithm", spec.algorithm)
    if algorithm.validate is not None:
        _validate_algorithm_options(suite, spec, algorithm.validate)
    # fail now, not after the first run has trained (unless `run` is yet to render the probe's corpus)
    probe_corpora = [] if spec.probe is None else [("data", spec.probe_data)]
    if spec.probe_in_domain_data is not None:
        probe_corpora.append(("in_domain", spec.probe_in_domain_data))
    for field, folder in probe_corpora:
        if is_pending_data(suite, folder):
            continue
        from offenc_bench.data import open_source

        try:
            probe_source = open_source(folder)
        except (OSError, ValueError) as err:
            raise suite.error(("probe", field), f"{err}; render a corpus with `offenc-bench make-videos`") from None
        if not probe_source.has_labels or "val" not in probe_source.splits:
            raise suite.error(("probe", field), f"{folder} is not a labelled corpus with a val split; "
                                                 "render one with `offenc-bench make-videos` (2 videos or more)")
        try:  # probe clips on the RL frame stack's time scale
            clip_stride(probe_source, suite_frame_interval(suite, registry))
        except ValueError as err:
            raise suite.error(("probe", field), str(err)) from None
    found: dict[str, Any] = {"frame_shape": list(frame_shape), "encoders": {}, "features": {}, "pretrain": {}}
    plans = plan_suite_pretraining(suite, registry) if plans is None else plans
    for i, ref in enumerate(suite.config.encoders):
        if ref.backend == "onnxruntime" and registry.get("encoder", ref.name).trainable:
            raise suite.error(("encoders", i, "backend"), f"encoder {ref.name!r} is trained by the RL loss; "
                                                          "only frozen encoders can run on onnxruntime")
        if ref.backend == "onnxruntime" and registry.get("encoder", ref.name).observation == "state":
            raise suite.error(("encoders", i, "backend"), f"encoder {ref.name!r} reads the env's state vector, "
                                                          "not clips; it has no ONNX export (remove backend)")
        checkpoint = checkpoint_file(suite, registry, i) if ref.checkpoint is not None else None
        if ref.pretrain is not None:
            found["pretrain"][ref.name] = pretrain_summary(suite, registry, i, plans)
        try:
            encoder_spec, encoder = build_encoder(registry, ref, checkpoint)
            shapes = probe_shapes(encoder, frame_shape, encoder_spec.observation)
        except CheckpointError as err:
            raise suite.error(("encoders", i, "checkpoint"), str(err)) from None
        except (ValueError, TypeError, RuntimeError, OSError) as err:  # OSError: a file an option names
            raise suite.error(("encoders", i), f"encoder {ref.name!r} with options {ref.options}: {err}") from None
        found["encoders"][ref.name] = shapes
        for j, head_ref in enumerate(suite.config.heads):
            if not suite.config.runs_pair(ref.name, head_ref.name):
                continue
            head: HeadSpec = registry.get("head", head_ref.name)
            try:
                shape = reduced_shape(head, shapes)
                head.build(shape, 1)
            except MissingTapError as err:
                raise suite.error(
                    ("heads", j), f"{err}: encoder {ref.name!r} cannot feed head {head_ref.name!r}. Leave the pair "
                    f"out with `exclude: [{{encoder: {ref.name}, head: {head_ref.name}}}]` (patterns such as "
                    f"\"{head_ref.name.split('_')[0]}_*\" work), or drop the head"
                ) from None
            except (ValueError, TypeError, RuntimeError) as err:
                raise suite.error(
                    ("heads", j), f"head {head_ref.name!r} on encoder {ref.name!r} features {shapes}: {err}"
                ) from None
            found["features"][f"{ref.name}/{head_ref.name}"] = list(shape)
    for i, control in enumerate(suite.config.controls):
        loc = ("controls", i)
        if control.encoder.pretrain is not None:  # the oracle: pretrained, but shown and run as a control
            found["pretrain"][control.encoder.name] = pretrain_summary(
                suite, registry, len(suite.config.encoders) + i, plans)
        try:
            encoder_spec, encoder = build_encoder(registry, control.encoder)
            shapes = probe_shapes(encoder, frame_shape, encoder_spec.observation)
            head = registry.get("head", control.head.name)
            shape = reduced_shape(head, shapes)
            head.build(shape, 1)
        except (ValueError, TypeError, RuntimeError) as err:
            raise suite.error(loc, f"control {control.encoder.name} x {control.head.name}: {err}") from None
        found["features"][f"{control.encoder.name}/{control.head.name}"] = list(shape)
    return found
