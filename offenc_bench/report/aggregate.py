"""Runs -> leaderboard entries: one per suite x encoder x head, with the paper's and the robust statistics.

Each number a table shows is computed here, once; :mod:`~offenc_bench.report.tables` only formats and
:mod:`~offenc_bench.report.figures` only draws. :func:`rules` is the text of every rule used, written
into each table's metadata so anyone can recompute the tables from the result files.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from offenc_bench.contracts import DEFAULT_ROLES
from offenc_bench.report.load import RunResult
from offenc_bench.report.stats import (
    BOOTSTRAP_RESAMPLES,
    CONFIDENCE,
    LAST_WINDOW,
    METRICS,
    episodes_to_threshold,
    first_window_means,
    iqm,
    last_window_means,
    median_of,
    median_over,
    probability_of_improvement,
    run_window,
    stratified_bootstrap_ci,
)
from offenc_bench.results.checks import SCORE_FIELDS
from offenc_bench.results.probe_values import probe_values

#: The roles P(improvement) compares a row against, first found first (contracts.ROLES): the paper's
#: end-to-end RL, then the untrained floor.
BASELINE_ROLES = ("baseline", "floor")
#: The validity rule: the state control's paper-view reward (median over seeds of its last-window mean) must
#: reach this (at most 2 lane invasions and no collision per 400 steps)...
VALID_REWARD = -5.0
#: ... and P(state > random) must be above 1/2 at the lower end of its confidence interval.
SEPARATED_P = 0.5

#: For results written before ``head_tap`` was recorded: heads whose network reads the ``proj`` tap (every
#: other built-in head reads ``fmap``). Newer results say which tap their head read.
LEGACY_PROJ_HEAD_PREFIXES = ("pro1d",)


@dataclass(frozen=True)
class Settings:
    """The knobs a report states in its metadata."""

    threshold: float = 0.0
    confidence: float = CONFIDENCE
    resamples: int = BOOTSTRAP_RESAMPLES
    seed: int = 0
    window: int = LAST_WINDOW


@dataclass
class Interval:
    """A point estimate with its confidence interval (NaN bounds when it cannot be estimated)."""

    value: float
    low: float = float("nan")
    high: float = float("nan")


@dataclass
class Entry:
    """One leaderboard row: every statistic of one suite x encoder x head over its runs."""

    suite: str
    encoder: str
    head: str
    runs: list[RunResult]
    seeds: list[int]
    episodes: int
    first: dict[str, float]
    last: dict[str, float]
    to_threshold: float  # median over seeds; inf: the median seed never reached it
    reached: int  # seeds that reached the threshold
    reward_iqm: Interval
    reward_by_route: dict[str, list[float]]
    scores: dict[str, Interval] = field(default_factory=dict)  # score_* IQMs, when records exist
    records: int = 0
    probe: dict[str, float] = field(default_factory=dict)  # tap or "tap.target" -> median R^2 over runs
    baseline: str | None = None
    improvement: Interval | None = None  # P(this > baseline with the same head)
    identical_to: list[str] = field(default_factory=list)  # entries whose curves equal this one's, seed by seed
    control: bool = False  # a control row (suite `controls:`): shown, never ranked
    role: str = "entry"  # contracts.ROLES: what the row does on its board (the suite's `roles:`)
    unverified: int = 0  # runs of schema version 1: no content digest, so edits cannot be detected
    auc_by_route: dict[str, list[float]] = field(default_factory=dict)  # per route, each run's reward AUC
    auc: Interval | None = None  # normalised AUC (random 0, state 1), IQM over runs x routes

    @property
    def key(self) -> tuple[str, str, str]:
        return (self.suite, self.encoder, self.head)

    @property
    def name(self) -> str:
        return f"{self.encoder}/{self.head}"

    @property
    def label(self) -> str:
        """The encoder as tables show it: controls say so."""
        return f"{self.encoder} (control)" if self.control else self.encoder

    @property
    def probe_tap(self) -> str:
        """The feature tap this entry's head reads (the one its probe R^2 is set against)."""
        return probe_tap(self.runs[0].data)


def per_route_rewards(run: RunResult, window: int = LAST_WINDOW) -> dict[str, float]:
    """A run's mean reward per route over its last ``run_window`` episodes (the robust view's unit)."""
    episodes = run.episodes
    tail = episodes[len(episodes) - run_window(len(episodes), window) :] if episodes else []
    sums: dict[str, list[float]] = defaultdict(list)
    for episode in tail:
        sums[str(episode["route_id"])].append(float(episode["reward"]))
    return {route: float(np.mean(values)) for route, values in sums.items()}


def per_route_auc(run: RunResult) -> dict[str, float]:
    """Per route, the area under the run's reward-vs-env-steps curve divided by its env steps: every env
    step carries the reward of the episode it belongs to, so the value is ``sum(reward * steps) / sum(steps)``
    over the route's training episodes. It counts the whole budget, so it separates entries that learn at
    different speeds before any of them converges."""
    totals: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0])
    for e in run.episodes:
        t = totals[str(e["route_id"])]
        t[0] += float(e["reward"]) * float(e["steps"])
        t[1] += float(e["steps"])
    return {route: area / steps for route, (area, steps) in totals.items() if steps > 0}


def per_route_scores(run: RunResult) -> dict[str, dict[str, float]]:
    """A run's evaluation scores per route (the mean where a route has several records)."""
    grouped: dict[str, list[dict[str, float]]] = defaultdict(list)
    for record in run.records:
        grouped[str(record["route_id"])].append(record["scores"])
    return {
        route: {name: float(np.mean([s[name] for s in scores])) for name in SCORE_FIELDS}
        for route, scores in grouped.items()
    }


def probe_tap(result: Mapping[str, Any]) -> str:
    """The feature tap a result's head read: its recorded ``head_tap`` (the head plugin's ``HeadSpec.tap``);
    for older results without it, ``proj`` for the built-in projection heads and ``fmap`` otherwise."""
    tap = result.get("head_tap")
    if tap:
        return str(tap)
    return "proj" if str(result["head"]).startswith(LEGACY_PROJ_HEAD_PREFIXES) else "fmap"


def _interval(strata: dict[str, list[float]], settings: Settings) -> Interval:
    values = [v for vs in strata.values() for v in vs]
    if not values:
        return Interval(float("nan"))
    low, high = stratified_bootstrap_ci(
        list(strata.values()),
        iqm,
        confidence=settings.confidence,
        n_resamples=settings.resamples,
        seed=settings.seed,
    )
    return Interval(float(iqm(values)), low, high)


def build_entry(suite: str, encoder: str, head: str, runs: Sequence[RunResult], settings: Settings) -> Entry:
    """All statistics of one entry (see :func:`rules` for what each is)."""
    runs = sorted(runs, key=lambda r: r.seed)
    windows = [run_window(len(r.episodes), settings.window) for r in runs]
    lasts = [last_window_means(r.episodes, w) for r, w in zip(runs, windows, strict=True)]
    firsts = [first_window_means(r.episodes, w) for r, w in zip(runs, windows, strict=True)]
    reached = [
        episodes_to_threshold(
            [e["reward"] for e in r.episodes],
            settings.threshold,
            run_window(len(r.episodes), settings.window),
        )
        for r in runs
    ]
    reward_by_route: dict[str, list[float]] = defaultdict(list)
    for run in runs:
        for route, value in per_route_rewards(run, settings.window).items():
            reward_by_route[route].append(value)
    entry = Entry(
        suite=suite,
        encoder=encoder,
        head=head,
        runs=list(runs),
        seeds=[r.seed for r in runs],
        episodes=min(len(r.episodes) for r in runs),
        first={m: median_over([f[m] for f in firsts]) for m in METRICS},
        last={m: median_over([last[m] for last in lasts]) for m in METRICS},
        to_threshold=median_of(reached),
        reached=sum(r is not None for r in reached),
        reward_iqm=_interval(dict(reward_by_route), settings),
        reward_by_route=dict(reward_by_route),
        control=any(r.control for r in runs),
        role=runs[0].role,
        unverified=sum(r.schema_version == 1 for r in runs),
    )
    auc_by_route: dict[str, list[float]] = defaultdict(list)
    for run in runs:
        for route, value in per_route_auc(run).items():
            auc_by_route[route].append(value)
    entry.auc_by_route = dict(auc_by_route)
    score_strata: dict[str, dict[str, list[float]]] = {name: defaultdict(list) for name in SCORE_FIELDS}
    for run in runs:
        entry.records += len(run.records)
        for route, scores in per_route_scores(run).items():
            for name in SCORE_FIELDS:
                score_strata[name][route].append(scores[name])
    if entry.records:
        entry.scores = {name: _interval(dict(score_strata[name]), settings) for name in SCORE_FIELDS}
    probes = [probe_values(r.probe) for r in runs if r.probe]
    for name in sorted({k for p in probes for k in p}):
        entry.probe[name] = median_over([p[name] for p in probes if name in p])
    return entry


def build_entries(runs: Sequence[RunResult], settings: Settings | None = None) -> list[Entry]:
    """One entry per suite x encoder x head (labels from :func:`~offenc_bench.report.load.label_runs`),
    with P(improvement) over the same head's baseline; sorted by suite, then reward, best first."""
    settings = settings or Settings()
    groups: dict[tuple[str, str, str], list[RunResult]] = defaultdict(list)
    for run in runs:
        groups[(run.suite_key, run.encoder_label, run.head_label)].append(run)
    entries = [build_entry(*key, group, settings) for key, group in groups.items()]
    by_head: dict[tuple[str, str, str], Entry] = {}
    for e in entries:  # the first row of a role (the plain name before variants labelled with a hash)
        if e.role in BASELINE_ROLES:
            by_head.setdefault((e.suite, e.head, e.role), e)
    for entry in entries:
        base = baseline_for(entry, by_head)
        if base is not None and base is not entry:
            entry.baseline = base.encoder
            entry.improvement = improvement(entry, base, settings)
    for entry in entries:
        entry.auc = normalised_auc(entry, entries, settings)
    flag_identical_curves(entries)
    entries.sort(key=rank_key)
    return entries


def rank_key(entry: Entry) -> tuple:
    """Rows of a suite best first, controls last (never ranked): by the normalised AUC where the suite has
    both references, else by the paper-view reward."""
    primary = entry.auc.value if entry.auc is not None else entry.last["reward"]
    return (entry.suite, entry.control, -_sortable(primary), -_sortable(entry.last["reward"]), entry.encoder,
            entry.head)


def _size(head: str) -> str:
    """A head's size suffix (``avg2d_xl`` -> ``xl``), to pair a pixel head with the state head of its size."""
    return head.rsplit("_", 1)[-1] if "_" in head else ""


def _reference_rows(rows: Sequence[Entry]) -> tuple[list[Entry], list[Entry]]:
    """The floor rows (``random`` by default) and the reference control rows (``state``) among ``rows``."""
    return ([e for e in rows if e.role == "floor"], [e for e in rows if e.role == "reference"])


def references_for(entry: Entry, entries: Sequence[Entry]) -> tuple[Entry | None, Entry | None]:
    """The ``random`` row (same head, else any) and the ``state`` control (same head size, else any) of the
    entry's suite: the 0 and the 1 of its normalised AUC."""
    randoms, states = _reference_rows([e for e in entries if e.suite == entry.suite])
    random = next((e for e in randoms if e.head == entry.head), randoms[0] if randoms else None)
    state = next((e for e in states if _size(e.head) == _size(entry.head)), states[0] if states else None)
    return random, state


def normalised_auc(entry: Entry, entries: Sequence[Entry], settings: Settings) -> Interval | None:
    """IQM over runs x routes of ``(auc - random_r) / (state_r - random_r)``, per route ``r`` the references'
    mean AUC there (see :func:`references_for`), with the stratified bootstrap interval; None without
    both references or where they do not differ."""
    random, state = references_for(entry, entries)
    if random is None or state is None:
        return None
    strata: dict[str, list[float]] = {}
    for route, values in entry.auc_by_route.items():
        lo, hi = random.auc_by_route.get(route), state.auc_by_route.get(route)
        if not lo or not hi:
            continue
        low, span = float(np.mean(lo)), float(np.mean(hi)) - float(np.mean(lo))
        if abs(span) < 1e-9:
            continue
        strata[route] = [(v - low) / span for v in values]
    return _interval(strata, settings) if strata else None


@dataclass(frozen=True)
class Verdict:
    """Whether a suite's board can rank at its budget: its state control learns and beats ``random``."""

    suite: str
    valid: bool | None  # None: the suite has no state control, so nobody can say
    text: str


def board_verdicts(entries: Sequence[Entry], settings: Settings) -> list[Verdict]:
    """One :class:`Verdict` per suite (see :data:`VALID_REWARD`, :data:`SEPARATED_P`)."""
    out = []
    for suite in sorted({e.suite for e in entries}):
        randoms, states = _reference_rows([e for e in entries if e.suite == suite])
        if not states:
            out.append(Verdict(suite, None, f"{suite}: no `state` control, so this board cannot say whether its "
                                            "budget lets any agent learn the task (add `controls: [{encoder: "
                                            "state, head: fc_s}]`)"))
            continue
        problems, facts = [], []
        for state in states:
            reward = state.last["reward"]
            facts.append(f"{state.name} reaches {reward:.2f}")
            if not reward >= VALID_REWARD:
                problems.append(f"{state.name} reaches only {reward:.2f} < {VALID_REWARD:g}")
            pairs = [(random, improvement(state, random, settings)) for random in randoms]
            for random, p in pairs:
                if not p.low > SEPARATED_P:  # NaN (a single run per route) fails too
                    problems.append(f"{state.name} is not separated from {random.name} "
                                    f"(P = {p.value:.2f} [{p.low:.2f}, {p.high:.2f}])")
            if pairs:
                facts.append(_separation_fact(state, pairs))
        if not randoms:
            problems.append("no `random` row to separate the state control from")
        rule = (f"the state control's reward must reach {VALID_REWARD:g} and P(state > random) be above "
                f"{SEPARATED_P:g} at the lower end of its {settings.confidence:.0%} interval")
        if problems:
            out.append(Verdict(suite, False, f"{suite}: NOT VALID at this budget: {'; '.join(problems)} ({rule})"))
        else:
            out.append(Verdict(suite, True, f"{suite}: valid: {'; '.join(facts)} ({rule})"))
    return out


def _separation_fact(state: Entry, pairs: Sequence[tuple[Entry, Interval]]) -> str:
    """How far ``state`` is above the ``random`` rows: the one P, or with several (a head board has one
    ``random`` row per head) the weakest of them, so the verdict stays a line however many heads there are."""
    def text(random: Entry, p: Interval) -> str:
        return f"P({state.name} > {random.name}) = {p.value:.2f} [{p.low:.2f}, {p.high:.2f}]"

    if len(pairs) == 1:
        return text(*pairs[0])
    random, p = min(pairs, key=lambda pair: pair[1].low)
    return (f"the lowest lower bound of P({state.name} > random) over the {len(pairs)} random rows is "
            f"{p.low:.2f} (weakest: {text(random, p)})")


def _curve_key(run: RunResult) -> str:
    """A digest of a run's per-episode curve (reward, steps, lane invasions, collisions, route)."""
    import hashlib
    import json

    rows = [[e["route_id"], e["reward"], e["steps"], e["lane_invasions"], e["collisions"]] for e in run.episodes]
    return hashlib.sha256(json.dumps(rows).encode()).hexdigest()


def flag_identical_curves(entries: Sequence[Entry]) -> None:
    """Set ``identical_to`` on every pair of entries of one suite whose runs have identical curves for
    every seed they share: two rows measuring one thing (e.g. a ``proj`` tap that is a pooling of ``fmap``
    fed to ``pro1d`` and ``avg1d``), which must not be read as two results."""
    curves = {id(e): {r.seed: _curve_key(r) for r in e.runs} for e in entries}
    for i, a in enumerate(entries):
        for b in entries[i + 1 :]:
            if a.suite != b.suite:
                continue
            shared = curves[id(a)].keys() & curves[id(b)].keys()
            if shared and all(curves[id(a)][s] == curves[id(b)][s] for s in shared):
                a.identical_to.append(b.name)
                b.identical_to.append(a.name)


def identical_curve_warnings(entries: Sequence[Entry]) -> list[str]:
    """One sentence per pair of entries with identical curves (see :func:`flag_identical_curves`)."""
    seen, out = set(), []
    for e in entries:
        for other in e.identical_to:
            pair = tuple(sorted((f"{e.suite}:{e.name}", f"{e.suite}:{other}")))
            if pair not in seen:
                seen.add(pair)
                out.append(f"{e.suite}: {pair[0].split(':', 1)[1]} and {pair[1].split(':', 1)[1]} have identical "
                           "learning curves for every seed: the two rows measure one thing, not two results")
    return out


def baseline_for(entry: Entry, by_head: dict[tuple[str, str, str], Entry]) -> Entry | None:
    """The row of the first of :data:`BASELINE_ROLES` other than the entry itself with the same suite and
    head (``by_head``: the suite's non-control rows by suite, head and role)."""
    for role in BASELINE_ROLES:
        found = by_head.get((entry.suite, entry.head, role))
        if found is not None and found is not entry:
            return found
    return None


def baseline_names(runs: Sequence[RunResult]) -> list[str]:
    """The encoders holding :data:`BASELINE_ROLES` among ``runs``, role by role (the default role's encoder
    where no run holds it), as the tables' metadata and rules name them."""
    names: list[str] = []
    for role in BASELINE_ROLES:
        held = sorted({str(r.data["encoder"]) for r in runs if r.role == role}) or [DEFAULT_ROLES[role]]
        names += [n for n in held if n not in names]
    return names


def improvement(a: Entry, b: Entry, settings: Settings) -> Interval:
    """P(a > b) on per-route rewards, strata = routes (see
    :func:`~offenc_bench.report.stats.probability_of_improvement`)."""
    p, low, high = probability_of_improvement(
        a.reward_by_route,
        b.reward_by_route,
        confidence=settings.confidence,
        n_resamples=settings.resamples,
        seed=settings.seed,
    )
    return Interval(p, low, high)


def _pairwise(entries: Sequence[Entry], settings: Settings, fixed: str, varied: str) -> list[dict[str, Any]]:
    """P(x > y) for every ordered pair of non-control entries that share ``suite`` and the attribute
    ``fixed``, differing in ``varied`` ("encoder" or "head")."""
    out = []
    groups: dict[tuple[str, str], list[Entry]] = defaultdict(list)
    for entry in entries:
        if not entry.control:  # controls are not compared with the entries
            groups[(entry.suite, getattr(entry, fixed))].append(entry)
    for (suite, value), group in sorted(groups.items()):
        for a in group:
            for b in group:
                if a is b:
                    continue
                p = improvement(a, b, settings)
                out.append({"suite": suite, fixed: value, "x": getattr(a, varied), "y": getattr(b, varied),
                            "p": p.value, "low": p.low, "high": p.high})
    return out


def pairwise_improvements(entries: Sequence[Entry], settings: Settings) -> list[dict[str, Any]]:
    """P(row > column) for every ordered pair of encoders with the same suite and head."""
    return _pairwise(entries, settings, fixed="head", varied="encoder")


def pairwise_head_improvements(entries: Sequence[Entry], settings: Settings) -> list[dict[str, Any]]:
    """P(row > column) for every ordered pair of heads with the same suite and encoder: the head board's
    question (the paper's "avg2D >= avg1D > Pro1D", read per encoder). ``x`` and ``y`` are heads."""
    return _pairwise(entries, settings, fixed="encoder", varied="head")


def _sortable(value: float) -> float:
    return -math.inf if math.isnan(value) else value


def rules(settings: Settings, baselines: Sequence[str] = ()) -> dict[str, str]:
    """Every aggregation rule a report uses, in words (the tables' metadata); ``baselines``: the encoders
    P(improvement) compares against (:func:`baseline_names`; the default roles' when empty)."""
    baselines = list(baselines) or [DEFAULT_ROLES[role] for role in BASELINE_ROLES]
    w = settings.window
    pct = f"{settings.confidence:.0%}"
    return {
        "paper_view": (
            f"Each run: mean over its last {w} training episodes (a third of its episodes if it has "
            f"fewer than {3 * w}); 'first': the same over its first episodes. Each row: median over "
            "seeds (the paper's median over seeds of a 100-episode moving average)."
        ),
        "episodes_to_threshold": (
            f"Per run: episodes until the trailing moving average of the reward over {w} "
            f"episodes (a third of the run for runs shorter than {3 * w}; full windows "
            f"only) first reaches {settings.threshold:g}. Each row: median over seeds; "
            "'never' when the median seed did not reach it."
        ),
        "robust_view": (
            f"Per run and route: mean reward over the run's last {w} training episodes (the same "
            "window as the paper's view) on that route. Each row: interquartile mean "
            "(scipy.stats.trim_mean(x, 0.25)) over all runs x routes, with a "
            f"{pct} percentile confidence interval from a stratified bootstrap "
            f"({settings.resamples} resamples of the runs within each route, scipy.stats.bootstrap, "
            f"seed {settings.seed}); no interval when every route has a single run."
        ),
        "probability_of_improvement": (
            "P(X > Y): per route, the Mann-Whitney U statistic over n*m of X's and "
            "Y's per-route rewards (ties count 1/2), averaged over the routes both "
            f"have, with the same stratified bootstrap {pct} interval. 'vs' is the "
            f"first of {', '.join(baselines)} (other than the row's own encoder) with the same head. "
            "Computed between the encoders of each head and, where an encoder has several heads, between the "
            "heads of each encoder (the head ablation)."
        ),
        "evaluation_scores": (
            "With schema-2 evaluation records (the CARLA leaderboard 1.0 scores of the final "
            "policy, one record per route): per run and route, the mean of its records; each "
            "row: IQM over runs x routes of score_composed (driving score), score_route (route "
            f"completion) and score_penalty (infraction penalty), with the same {pct} "
            "stratified bootstrap interval."
        ),
        "probe": (
            "Linear-probe R^2 (see offenc_bench.run.probe): per run and feature tap, the mean held-out R^2 "
            "over the targets (lateral offset, heading error, gap ahead, road offset); each row: median "
            "over the "
            "runs that have a probe. The scatter sets the paper-view reward against the R^2 of the tap "
            "the head reads (the result's head_tap: proj for pro1d heads, fmap for the others). The "
            "Linear probe table gives each encoder's R^2 per tap and target with a 95% bootstrap interval "
            "over the held-out videos, between two reference rows on the same clips (a 3D-ResNet18 of the "
            "same width trained on the targets; raw pixels), and marks targets whose ridge penalty is an end of the "
            "grid."
        ),
        "normalised_auc": (
            "Per run and route: the area under the reward-vs-env-steps curve over the whole budget, divided "
            "by the env steps (each step carries its episode's reward: sum(reward x steps) / sum(steps) over "
            "the route's training episodes). Normalised per route between the suite's `random` row (0, same "
            "head when there is one) and its `state` control (1, same head size): (x - random) / (state - "
            "random) with the references' mean over their runs. Each row: IQM over runs x routes with the "
            f"same stratified bootstrap {pct} interval. It separates entries that learn at different speeds "
            "before they converge."
        ),
        "validity": (
            f"A board ranks only where its `state` control (privileged ground truth, FC head of the same size) "
            f"learns at the budget: its paper-view reward reaches {VALID_REWARD:g} (at most 2 lane invasions "
            f"and no collision per 400 steps) and P(state > random) is above {SEPARATED_P:g} at the lower end "
            f"of its {pct} interval. Control rows are shown for reference and never ranked."
        ),
        "sorting": "Rows sorted by suite, then normalised AUC (the paper-view reward where a suite has no "
                   "random row or state control), best first; control rows last.",
    }
