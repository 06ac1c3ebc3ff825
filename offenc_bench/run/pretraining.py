"""A suite's pretrainings: each ``pretrain`` block planned (data, settings on the env's time scale, cache
key), each entry's checkpoint file resolved (a named ``checkpoint`` by its SHA-256; a block's under
``OUT/checkpoints/<scheme>-<key>.pt``), and the missing ones trained before the runs that need them."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

from rich.console import Console

from offenc_bench.console import log_console
from offenc_bench.contracts import EncoderSpec
from offenc_bench.plugins import PluginRegistry
from offenc_bench.pretrain.checkpoints import CheckpointError, file_digest
from offenc_bench.pretrain.config import OptionError, split_settings
from offenc_bench.pretrain.plan import PretrainPlan, check_pretrain_options, plan_pretraining, run_plan
from offenc_bench.run.components import suite_frame_interval
from offenc_bench.run.identity import file_stem, is_finished, run_dir, run_id
from offenc_bench.suite.corpus import is_pending_data
from offenc_bench.suite.runs import RunSpec, Suite
from offenc_bench.suite.schema import EncoderRef, PluginRef

#: Where a suite's pretrained checkpoints are cached, under the run output directory.
CHECKPOINT_DIR = "checkpoints"


def _schemes(registry: PluginRegistry) -> str:
    return ", ".join(n for n in registry.names("encoder") if registry.get("encoder", n).pretrain is not None)


def pretrain_loader_workers(suite: Suite, declared: int | None) -> int | None:
    """A pretraining's data-loader workers: the block's ``num_workers``; else, where the suite declares
    ``resources.pretrain_cpus``, all but one of them (decoding the clips bounds a paper-size pretraining:
    ``plan``); else None (the loop's default). An execution setting: no checkpoint or run id depends on it."""
    if declared is not None:
        return declared
    resources = suite.config.resources
    if resources is not None and resources.pretrain_cpus:
        return max(1, math.floor(resources.pretrain_cpus) - 1)
    return None


def _pretrain_settings(suite: Suite, index: int, frame_interval: float) -> tuple[Path, dict[str, Any]]:
    """Entry ``index``'s (of :meth:`Suite.encoder_entries`) pretrain data folder (resolved) and its other
    settings, ``image_size`` defaulting to the env's so the encoder is pretrained at the resolution it
    will see, and ``frame_interval`` set to the env's step so it is pretrained on the time scale it will
    see."""
    at, ref = suite.encoder_entries()[index]
    settings = ref.pretrain.model_dump()
    data = suite.resolve_path(settings.pop("data"))
    env_size = suite.config.env.options.get("image_size")
    if "image_size" not in settings and isinstance(env_size, int) and not isinstance(env_size, bool):
        settings["image_size"] = env_size
    if settings.get("frame_interval") is None:  # absent or null: the env's step
        settings["frame_interval"] = frame_interval
    workers = pretrain_loader_workers(suite, settings.get("num_workers"))
    if workers is not None:
        settings["num_workers"] = workers
    given = settings["frame_interval"]
    if isinstance(given, int | float) and not isinstance(given, bool) and abs(given - frame_interval) > 1e-9:
        raise suite.error(
            (*at, "pretrain", "frame_interval"),
            f"{given:g} s, but the env {suite.config.env.name!r} steps every {frame_interval:g} s, so the frozen "
            "encoder would see motion at another speed than it learned; remove frame_interval (it defaults to "
            "the env's step) or change the env's dt",
        )
    return data, settings


def plan_encoder_pretraining(
    suite: Suite, registry: PluginRegistry, index: int, device: str | None = None
) -> PretrainPlan | None:
    """The :class:`~offenc_bench.pretrain.plan.PretrainPlan` of encoder entry ``index``'s ``pretrain`` block
    (an index of :meth:`Suite.encoder_entries`: the ``encoders``, then the controls' encoders).

    ``data`` is relative to the suite file; ``image_size`` defaults to the env's. When ``data`` is one of
    the suite's corpora and not rendered yet, only the options are checked and None is returned (``run``
    renders the corpus first). Errors point at the block's line and field.
    """
    at, ref = suite.encoder_entries()[index]
    loc = (*at, "pretrain")
    if ref.pretrain is None:
        raise ValueError(f"encoder entry {index} has no pretrain block")
    spec: EncoderSpec = registry.get("encoder", ref.name)
    if spec.pretrain is None:
        raise suite.error(loc, f"encoder {ref.name!r} has no pretraining scheme; schemes: {_schemes(registry)}")
    data, settings = _pretrain_settings(suite, index, suite_frame_interval(suite, registry))
    try:
        if is_pending_data(suite, data):
            check_pretrain_options(spec, ref.options, settings, device)
            return None
        return plan_pretraining(spec, data, ref.options, settings, device)
    except OptionError as err:
        raise suite.error((*loc, err.key) if err.key else loc, str(err)) from None
    except (ValueError, TypeError) as err:
        raise suite.error((*at, "options"), f"encoder {ref.name!r}: {err}") from None


def plan_suite_pretraining(
    suite: Suite, registry: PluginRegistry, device: str | None = None
) -> dict[int, PretrainPlan]:
    """Plans of every encoder entry with a ``pretrain`` block, by index of :meth:`Suite.encoder_entries`
    (those whose data is a not-yet-rendered corpus of the suite are checked but left out)."""
    plans = {i: plan_encoder_pretraining(suite, registry, i, device)
             for i, (_, ref) in enumerate(suite.encoder_entries()) if ref.pretrain is not None}
    return {i: plan for i, plan in plans.items() if plan is not None}


def checkpoint_file(suite: Suite, registry: PluginRegistry, index: int) -> Path:
    """An entry's ``checkpoint``, resolved against the suite file; it must exist and have a scheme."""
    ref: EncoderRef = suite.config.encoders[index]
    loc = ("encoders", index, "checkpoint")
    spec: EncoderSpec = registry.get("encoder", ref.name)
    if spec.pretrain is None:
        raise suite.error(loc, f"encoder {ref.name!r} is not pretrained, so it loads no checkpoint; "
                               f"schemes that do: {_schemes(registry)}")
    path = suite.resolve_path(ref.checkpoint or "")
    if not path.is_file():
        raise suite.error(loc, f"checkpoint file {str(path)!r} not found (paths are relative to the suite file); "
                               f"write one with `offenc-bench pretrain --scheme {ref.name} --out FILE`")
    return path


def pretrain_summary(suite: Suite, registry: PluginRegistry, index: int,
                      plans: dict[int, PretrainPlan]) -> dict[str, Any]:
    """What ``validate`` shows of entry ``index``'s (:meth:`Suite.encoder_entries`) pretrain block."""
    ref = suite.encoder_entries()[index][1]
    if index in plans:
        plan = plans[index]
        return {"data": str(plan.data), "videos": len(plan.source), "steps": plan.config.steps,
                "image_size": plan.config.image_size, "checkpoint": f"{file_stem(ref.name)}-{plan.key}.pt"}
    # its data is a corpus of the suite, rendered by `run` first; plan_suite_pretraining already checked
    # its options, so only the loop settings are shown here
    data, settings = _pretrain_settings(suite, index, suite_frame_interval(suite, registry))
    cfg, _ = split_settings(registry.get("encoder", ref.name), settings)
    return {"data": str(data), "videos": None, "steps": cfg.steps, "image_size": cfg.image_size,
            "checkpoint": f"{file_stem(ref.name)}-<key once the corpus exists>.pt"}


def _entry_key(ref: PluginRef) -> str:
    return json.dumps(ref.identity() if isinstance(ref, EncoderRef) else ref.model_dump(), sort_keys=True)


@dataclasses.dataclass(frozen=True)
class PendingPretraining:
    """One checkpoint a suite's ``pretrain`` block asks for: its plan, its cache file and the runs it feeds
    (their indices in the suite's run order)."""

    plan: PretrainPlan
    path: Path
    runs: tuple[int, ...]

    def skip_reason(self, runs: list[RunSpec], out: Path, positions: set[int] | None = None) -> str | None:
        """Why it need not be trained (cached, or every run of ``positions`` using it is finished). A cached
        file whose weights no longer match the digest it records is set aside (``<name>.damaged``) with a
        warning, and pretrained again."""
        if self.path.exists() and not _set_aside_if_damaged(self.path):
            return f"pretrained checkpoint cached, skipped ({self.path})"
        mine = [i for i in self.runs if positions is None or i in positions]
        if all(is_finished(run_dir(out, runs[i])) for i in mine):
            return f"every run using it is finished; not pretraining {self.path.name}"
        return None


def resolve_checkpoints(
    suite: Suite,
    registry: PluginRegistry,
    out: Path,
    device: str = "cpu",
    plans: dict[int, PretrainPlan] | None = None,
) -> tuple[list[RunSpec], list[PendingPretraining]]:
    """The suite's runs with each encoder's checkpoint file filled in, and the pretrainings behind them.

    An entry's ``checkpoint`` is used as is (identified by its SHA-256). A ``pretrain`` block's
    checkpoint is ``OUT/checkpoints/<scheme>-<key>.pt``, ``key`` hashing the data fingerprint and the
    resolved configuration; entries with the same block share one. Nothing is trained here.
    """
    plans = plan_suite_pretraining(suite, registry, device) if plans is None else plans
    weights: dict[str, tuple[str, str]] = {}
    pending: dict[str, tuple[PretrainPlan, Path]] = {}
    for i, (_, ref) in enumerate(suite.encoder_entries()):
        key = _entry_key(ref)
        if key in weights:
            continue
        if ref.checkpoint is not None:
            path = checkpoint_file(suite, registry, i)
            weights[key] = (str(path), f"sha256:{file_digest(path)}")
        elif i in plans:
            name = f"{file_stem(ref.name)}-{plans[i].key}"
            path = Path(out) / CHECKPOINT_DIR / f"{name}.pt"
            weights[key] = (str(path), name)
            pending[key] = (plans[i], path)
    runs = []
    for run in suite.runs():
        path, ident = weights.get(_entry_key(run.encoder), (None, None))
        runs.append(dataclasses.replace(run, checkpoint=path, checkpoint_id=ident))
    jobs = [
        PendingPretraining(plan, path, tuple(i for i, r in enumerate(runs) if _entry_key(r.encoder) == key))
        for key, (plan, path) in pending.items()
    ]
    check_recorded_weights(runs, out)
    return runs, jobs


class WeightsMismatchError(CheckpointError):
    """Finished runs were trained on other weights than the checkpoint file their unfinished siblings
    would load now (a checkpoint id names a recipe; two pretrainings of one recipe can differ)."""


def check_recorded_weights(runs: list[RunSpec], out: Path) -> list[str]:
    """Compare each checkpoint file with the SHA-256 its finished runs recorded
    (``provenance.encoder_checkpoint_sha256``). Where they differ and a run still to train would load
    the file, :class:`WeightsMismatchError` (finished and new runs of one entry would sit on other weights
    in one table); where every run of it is finished, a warning. Returns the warnings given."""
    import warnings

    from offenc_bench.results.document import load_result

    by_file: dict[str, list[RunSpec]] = {}
    for run in runs:
        if run.checkpoint is not None:
            by_file.setdefault(run.checkpoint, []).append(run)
    given = []
    for file, users in by_file.items():
        path = Path(file)
        if not path.is_file():
            continue
        finished = [run for run in users if is_finished(run_dir(out, run))]
        recorded: dict[str, list[str]] = {}
        for run in finished:
            try:
                digest = load_result(run_dir(out, run))["provenance"].get("encoder_checkpoint_sha256")
            except (ValueError, KeyError, TypeError):
                continue  # a result the report will refuse itself, naming the file
            if digest:
                recorded.setdefault(digest, []).append(run_id(run))
        if not recorded:  # no finished run to compare with: the file need not be read
            continue
        current = file_digest(path, 64)
        other = {digest: ids for digest, ids in recorded.items() if digest != current}
        if not other:
            continue
        shown = "; ".join(f"{', '.join(ids[:3])}{' ...' if len(ids) > 3 else ''} recorded {digest[:16]}..."
                          for digest, ids in other.items())
        message = (f"{path} holds weights with SHA-256 {current[:16]}..., but finished runs were trained on "
                   f"other weights ({shown})")
        if len(finished) < len(users):
            raise WeightsMismatchError(
                f"{message}; the runs still to train would use other weights than their finished siblings. "
                "Put back the checkpoint those runs were trained on (a board keeps its weights in "
                "leaderboard/checkpoints/), or delete the finished runs' folders to train every run on this one")
        warnings.warn(f"{message}; every run of it is finished, so nothing trains on it now", UserWarning,
                      stacklevel=2)
        given.append(message)
    return given


def _set_aside_if_damaged(path: Path) -> bool:
    """True (and the file renamed to ``<name>.damaged``, with a warning) when a cached checkpoint's
    weights no longer match the digest it records."""
    import warnings

    from offenc_bench.pretrain.checkpoints import DamagedCheckpointError, read_encoder_checkpoint

    try:
        read_encoder_checkpoint(path)
    except DamagedCheckpointError as err:
        aside = path.with_name(path.name + ".damaged")
        path.replace(aside)
        warnings.warn(f"{err}; set aside as {aside.name} and pretrained again", UserWarning, stacklevel=3)
        return True
    return False


def prepare_checkpoints(
    suite: Suite,
    registry: PluginRegistry,
    out: Path,
    device: str = "cpu",
    console: Console | None = None,
    plans: dict[int, PretrainPlan] | None = None,
    positions: set[int] | None = None,
) -> list[RunSpec]:
    """The suite's runs with each encoder's checkpoint filled in (:func:`resolve_checkpoints`), pretraining
    those still missing, one after another.

    A checkpoint is trained (or resumed) only when absent and some run that uses it is not finished, so a
    rerun skips it. With ``positions`` (indices into the suite's run order: a shard's slice) only the
    checkpoints those runs need are trained.
    """
    console = console or log_console()
    runs, jobs = resolve_checkpoints(suite, registry, out, device, plans)
    for job in jobs:
        name = job.plan.spec.name
        reason = job.skip_reason(runs, out, positions)
        if reason is not None:
            console.print(f"{name}: {reason}", highlight=False)
            continue
        console.print(f"{name}: pretraining {job.plan.config.steps} steps on {job.plan.data} "
                      f"({len(job.plan.source)} videos) into {job.path}", highlight=False)
        run_plan(job.plan, job.path, console=console)
    return runs
