"""``offenc-bench verify``: run a small fixed suite and compare it with reference numbers shipped in the package.

A board is only worth trusting on an install that reproduces the published numbers. ``verify`` runs the
packaged suite ``assets/verify/verify.yaml`` (random avg2d_s and the state control on the quick suite's env,
about a minute on 2 cores) into ``--out`` (default ``runs/verify``), reads the results back through the
report's checks (so a ``result.json`` edited by hand fails its digest), and compares each run's numbers with
``assets/verify/reference.json`` within the tolerances written there:

* the number of training episodes (relative tolerance);
* the mean reward per episode over the whole run (absolute tolerance, reward points);
* the reward curve: the mean reward of each quarter of the run's episodes (absolute tolerance, reward points);
* the lane invasions and collisions summed over the run (relative tolerance);
* each evaluation route record's ``score_route``, ``score_penalty`` and ``score_composed``.

On the machine that made the reference every difference is 0: the suite is seeded and PPO is deterministic
on one CPU type. Another CPU type (another vector instruction set) may round a float differently and send
the runs down another path, as far from the reference as another seed's; the tolerances are sized from the
suite's own seeds to absorb that (see ``TOLERANCES``). What they still catch is a change of the task or the
scoring: a collision penalty of -20 instead of -30 moves the run's mean reward by twice its tolerance. A
smaller change hides in the path noise of another CPU type; on the reference's CPU type any change shows,
since every difference there is 0 (``verify`` says so when it is).

Verify has two parts. The state control (``head_tap`` ``state``: an MLP on the env's ground truth, whose float
path has been the same on every CPU type seen) is compared **exactly**: every number equal to the reference
(its runs are listed under ``exact`` in the reference). The pixel row is judged **statistically**, within the
tolerances above, sized from the spread of the suite's seeds. A change of the task or of the scoring (a
collision penalty of -20) fails both parts.

``--write-reference`` writes the reference from the current results (for maintainers, after a change that is
meant to move the numbers; commit it with the change).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

#: The packaged suite and its reference numbers.
SUITE_RESOURCE = "assets/verify/verify.yaml"
REFERENCE_RESOURCE = "assets/verify/reference.json"
#: Each run's episodes are cut into this many consecutive blocks for the reward curve.
CURVE_BLOCKS = 4
#: The CARLA route-record scores compared.
SCORES = ("score_route", "score_penalty", "score_composed")
#: What a fresh install may differ by (written into the reference, and read back from it).
TOLERANCES: dict[str, float] = {
    "episodes_rel": 0.62,
    "mean_reward_abs": 4.0,
    "curve_reward_abs": 11.5,
    "events_rel": 0.70,
    "score_route_abs": 15.0,
    "score_penalty_abs": 0.65,
    "score_composed_abs": 16.0,
}
# How they were sized (2026-12-24): another CPU type's rounding sends a run down another path, and after 10
# PPO iterations that path is as far from the reference as another seed's. Seeds 1-30 of both rows, and seed
# 0 on the three CPU types seen so far, deviate from the reference by at most: episodes 49% (`random` seed 0
# on the machine of 2026-12-24: 91 against 61; seeds 1-30 gave 50 to 90), a quarter's mean reward 9.1,
# events 54%, score_route 9.8, score_penalty 0.42, score_composed 10.3, the whole run's mean reward 3.1 (the
# state control's seeds; `random`'s 1.2). Each tolerance is 1.25 times that, or the earlier, wider value
# sized on 5 seeds (1.5x; 0.40 for the episodes, which the third CPU type exceeded). The mean reward over
# the run is the sharp check: a collision penalty of -20 instead of -30 moves it by 8.7 and 8.9 (random,
# state; 8.5 and 8.9 on the machine of 2026-12-24), twice its tolerance, while its quarters, each a quarter
# of the episodes, move by 7-10 and are noisier.


def packaged(name: str) -> Path:
    """Path of a file shipped with the package."""
    return Path(str(resources.files("offenc_bench").joinpath(name)))


def _block_bounds(n: int) -> list[tuple[int, int]]:
    """The [start, stop) episode indices of the curve's :data:`CURVE_BLOCKS` consecutive blocks of ``n``."""
    return [(i * n // CURVE_BLOCKS, (i + 1) * n // CURVE_BLOCKS) for i in range(CURVE_BLOCKS)]


def run_numbers(result: dict[str, Any]) -> dict[str, Any]:
    """The numbers ``verify`` compares of one result document."""
    episodes = result["episodes"]
    n = len(episodes)
    blocks = [episodes[start:stop] for start, stop in _block_bounds(n)]
    return {
        "episodes": n,
        "curve": [round(sum(e["reward"] for e in b) / len(b), 4) if b else None for b in blocks],
        "lane_invasions": int(sum(e["lane_invasions"] for e in episodes)),
        "collisions": int(sum(e["collisions"] for e in episodes)),
        "records": {str(r["route_id"]): {k: round(float(r["scores"][k]), 4) for k in SCORES}
                    for r in result.get("records") or []},
    }


def run_mean_reward(numbers: dict[str, Any]) -> float | None:
    """The run's mean episode reward, from its quarters (:func:`run_numbers`' blocks) weighted by their sizes,
    so a reference that stores only the quarters gives it too (to the quarters' 4 decimals)."""
    n, curve = numbers["episodes"], numbers["curve"]
    sizes = [stop - start for start, stop in _block_bounds(n)]
    if n == 0 or any(q is None for q, size in zip(curve, sizes, strict=True) if size):
        return None
    return round(sum(q * size for q, size in zip(curve, sizes, strict=True) if size) / n, 4)


def run_key(result: dict[str, Any]) -> str:
    return f"{result['encoder']}/{result['head']}/s{result['seed']}"


@dataclass(frozen=True)
class Check:
    """One compared number."""

    run: str
    quantity: str
    reference: float | None
    measured: float | None
    tolerance: str
    passed: bool


def _within_abs(ref: float | None, got: float | None, tol: float) -> bool:
    return ref is not None and got is not None and math.isfinite(got) and abs(got - ref) <= tol


def _within_rel(ref: float, got: float, tol: float) -> bool:
    return abs(got - ref) <= tol * max(abs(ref), 1.0)


def _exact_checks(key: str, ref: dict[str, Any], got: dict[str, Any]) -> list[Check]:
    """Every number of an exact run (the state control): equal to the reference, or it fails."""
    def check(quantity: str, r: Any, g: Any) -> Check:
        return Check(key, quantity, r, g, "exact", r is not None and g is not None and r == g)

    checks = [check("episodes", ref["episodes"], got["episodes"]),
              check("mean reward per episode", run_mean_reward(ref), run_mean_reward(got))]
    checks += [check(f"reward, quarter {i + 1} of the episodes", r, g)
               for i, (r, g) in enumerate(zip(ref["curve"], got["curve"], strict=True))]
    checks += [check(f"{name.replace('_', ' ')} (sum)", ref[name], got[name]) for name in ("lane_invasions", "collisions")]
    checks += [check(f"route {route} {name}", value, got["records"].get(route, {}).get(name))
               for route, scores in ref["records"].items() for name, value in scores.items()]
    return checks


def exact_runs(results: list[dict[str, Any]]) -> list[str]:
    """The run keys compared exactly: the state control's (its head reads the env's ground truth)."""
    return sorted(run_key(r) for r in results if r.get("head_tap") == "state")


def compare(reference: dict[str, Any], measured: dict[str, dict[str, Any]]) -> list[Check]:
    """Every check of ``measured`` (run key -> :func:`run_numbers`) against ``reference``: exact for the runs
    its ``exact`` list names, within its tolerances for the others."""
    tol = {**TOLERANCES, **reference.get("tolerances", {})}
    exact = set(reference.get("exact", ()))
    checks: list[Check] = []
    for key, ref in reference["runs"].items():
        got = measured.get(key)
        if got is None:
            checks.append(Check(key, "run present", None, None, "-", False))
            continue
        if key in exact:
            checks += _exact_checks(key, ref, got)
            continue
        checks.append(Check(key, "episodes", ref["episodes"], got["episodes"], f"±{tol['episodes_rel']:.0%}",
                            _within_rel(ref["episodes"], got["episodes"], tol["episodes_rel"])))
        mean_ref, mean_got = run_mean_reward(ref), run_mean_reward(got)
        checks.append(Check(key, "mean reward per episode", mean_ref, mean_got, f"±{tol['mean_reward_abs']:g}",
                            _within_abs(mean_ref, mean_got, tol["mean_reward_abs"])))
        for i, (r, g) in enumerate(zip(ref["curve"], got["curve"], strict=True)):
            checks.append(Check(key, f"reward, quarter {i + 1} of the episodes", r, g,
                                f"±{tol['curve_reward_abs']:g}", _within_abs(r, g, tol["curve_reward_abs"])))
        for name in ("lane_invasions", "collisions"):
            checks.append(Check(key, f"{name.replace('_', ' ')} (sum)", ref[name], got[name],
                                f"±{tol['events_rel']:.0%}", _within_rel(ref[name], got[name], tol["events_rel"])))
        for route, scores in ref["records"].items():
            for name, value in scores.items():
                mine = got["records"].get(route, {}).get(name)
                limit = tol[f"{name}_abs"]
                checks.append(Check(key, f"route {route} {name}", value, mine, f"±{limit:g}",
                                    _within_abs(value, mine, limit)))
    for key in sorted(set(measured) - set(reference["runs"])):
        checks.append(Check(key, "run in the reference", None, None, "-", False))
    return checks


def reference_document(measured: dict[str, dict[str, Any]], commit: str | None,
                       exact: list[str] = ()) -> dict[str, Any]:
    """The ``reference.json`` for these numbers; ``exact``: the runs compared exactly (:func:`exact_runs`)."""
    return {"suite": "verify", "commit": commit, "tolerances": TOLERANCES, "exact": list(exact), "runs": measured}


def load_results(directory: Path) -> list[dict[str, Any]]:
    """The verify suite's result documents under ``directory``, read through the report's checks (digest
    included)."""
    from offenc_bench.report.load import read_results

    return [r.data for r in read_results([directory])]


def format_checks(checks: list[Check]) -> list[str]:
    """One line per check, failures marked."""
    def num(value: float | None) -> str:
        return "-" if value is None else f"{value:g}"

    width = max((len(f"{c.run} {c.quantity}") for c in checks), default=0)
    return [f"{'ok  ' if c.passed else 'FAIL'} {f'{c.run} {c.quantity}':<{width}}  reference {num(c.reference):>8}  "
            f"measured {num(c.measured):>8}  tolerance {c.tolerance}" for c in checks]


def load_reference(path: Path | None = None) -> dict[str, Any]:
    """The shipped reference (or ``path``); ``ValueError`` names a missing or unreadable file."""
    path = path or packaged(REFERENCE_RESOURCE)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: cannot read the verify reference ({err})") from None
