"""``offenc-bench verify``: run a small fixed suite and compare it with reference numbers shipped in the package.

A board is only worth trusting on an install that reproduces the published numbers. ``verify`` runs the
packaged suite ``assets/verify/verify.yaml`` (random avg2d_s and the state control on the quick suite's env,
about a minute on 2 cores) into ``--out`` (default ``runs/verify``), reads the results back through the
report's checks (so a ``result.json`` edited by hand fails its digest), and compares each run's numbers with
``assets/verify/reference.json`` within the tolerances written there:

* the number of training episodes (relative tolerance);
* the reward curve: the mean reward of each quarter of the run's episodes (absolute tolerance, reward points);
* the lane invasions and collisions summed over the run (relative tolerance);
* each evaluation route record's ``score_route``, ``score_penalty`` and ``score_composed``.

On the machine that made the reference every difference is 0: the suite is seeded and PPO is deterministic
on one CPU type. Another CPU type (another vector instruction set) may round a float differently and send
the runs down another path, which the tolerances are sized to absorb; a broken install (another
highway-env, black frames, a changed reward) moves numbers far beyond them.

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
    "episodes_rel": 0.15,
    "curve_reward_abs": 6.0,
    "events_rel": 0.35,
    "score_route_abs": 15.0,
    "score_penalty_abs": 0.25,
    "score_composed_abs": 15.0,
}


def packaged(name: str) -> Path:
    """Path of a file shipped with the package."""
    return Path(str(resources.files("offenc_bench").joinpath(name)))


def run_numbers(result: dict[str, Any]) -> dict[str, Any]:
    """The numbers ``verify`` compares of one result document."""
    episodes = result["episodes"]
    n = len(episodes)
    blocks = [episodes[i * n // CURVE_BLOCKS:(i + 1) * n // CURVE_BLOCKS] for i in range(CURVE_BLOCKS)]
    return {
        "episodes": n,
        "curve": [round(sum(e["reward"] for e in b) / len(b), 4) if b else None for b in blocks],
        "lane_invasions": int(sum(e["lane_invasions"] for e in episodes)),
        "collisions": int(sum(e["collisions"] for e in episodes)),
        "records": {str(r["route_id"]): {k: round(float(r["scores"][k]), 4) for k in SCORES}
                    for r in result.get("records") or []},
    }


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


def compare(reference: dict[str, Any], measured: dict[str, dict[str, Any]]) -> list[Check]:
    """Every check of ``measured`` (run key -> :func:`run_numbers`) against ``reference``."""
    tol = {**TOLERANCES, **reference.get("tolerances", {})}
    checks: list[Check] = []
    for key, ref in reference["runs"].items():
        got = measured.get(key)
        if got is None:
            checks.append(Check(key, "run present", None, None, "-", False))
            continue
        checks.append(Check(key, "episodes", ref["episodes"], got["episodes"], f"±{tol['episodes_rel']:.0%}",
                            _within_rel(ref["episodes"], got["episodes"], tol["episodes_rel"])))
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


def reference_document(measured: dict[str, dict[str, Any]], commit: str | None) -> dict[str, Any]:
    """The ``reference.json`` for these numbers."""
    return {"suite": "verify", "commit": commit, "tolerances": TOLERANCES, "runs": measured}


def load_measured(directory: Path) -> dict[str, dict[str, Any]]:
    """The verify suite's results under ``directory``, read through the report's checks (digest included)."""
    from offenc_bench.report.load import read_results

    runs = read_results([directory])
    return {run_key(r.data): run_numbers(r.data) for r in runs}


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
