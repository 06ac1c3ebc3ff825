"""Which pairs of rows a board resolves at its confidence level, and roughly what budget would resolve the rest.

A pair is *resolved* when the interval of P(better > worse) lies wholly above 1/2. For an *open* pair the
report gives the seeds per row that would resolve it if P stayed where it is and the interval's lower
half-width narrowed as 1/sqrt(seeds), the usual scaling of a bootstrap interval over independent runs:

    seeds_needed = ceil(seeds * ((p - low) / (p - 1/2)) ** 2)

A rough guide to the budget, not a power analysis: P itself moves as seeds are added (a bimodal row's
P can go either way). A pair whose P, as printed (2 digits), is within :data:`TIE` of 1/2 is a *tie*:
the rule gives no useful number there, and the board does not tell the two rows apart.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from offenc_bench.report.stats import probability_of_improvement

#: |P - 1/2| below this: a tie, no seed count is given.
TIE = 0.05
#: Estimates above this many seeds per row are reported as "more than".
MAX_SEEDS = 100


def seeds_to_resolve(p: float, low: float, seeds: int) -> int | None:
    """Seeds per row at which the lower end of P's interval would clear 1/2 (see the module docstring);
    ``None`` for a tie (P within :data:`TIE` of 1/2). ``p`` is the better row's P, at least 1/2."""
    margin = p - 0.5
    if round(margin, 2) < TIE:  # as the tables show P (2 digits), so a printed 0.55 is never called a tie
        return None
    return max(seeds + 1, math.ceil(seeds * ((p - low) / margin) ** 2))


def _missing(value: float | None) -> bool:
    return value is None or math.isnan(value)


def _p(pair: dict[str, Any]) -> float:
    """A pair's P for ordering: an undefined P sorts below every other."""
    return -math.inf if _missing(pair["p"]) else pair["p"]


def resolution_rows(pairs: Sequence[dict[str, Any]], rows: Sequence[dict[str, Any]],
                    within: str = "head") -> list[dict[str, Any]]:
    """One entry per unordered pair of ``pairs``, oriented so that ``better`` is the side with the larger
    P, with its status and, for an open pair, the seeds per row that would resolve it. ``within`` is what
    the two sides of a pair share: "head" for ``pairwise_improvements`` (``better``/``worse`` are encoders),
    "encoder" for ``pairwise_head_improvements`` (they are heads). ``seeds`` is the fewer of the two rows'.
    Statuses: resolved; open; tie (P, as printed, within :data:`TIE` of 1/2); too few seeds (a row with
    one seed: its spread is not in the interval); no interval; no estimate (P undefined, e.g. no route in
    common). Resolved pairs come first, then open ones by the seeds they need, then the rest."""
    seeds = {(r["suite"], r["head"], r["encoder"]): int(r["seeds"]) for r in rows if not r.get("control")}

    def seeds_of(pair: dict[str, Any], name: str) -> int:
        head, encoder = (pair["head"], name) if within == "head" else (name, pair["encoder"])
        return seeds.get((pair["suite"], head, encoder), 0)

    sides: dict[tuple[str, str, frozenset[str]], dict[str, Any]] = {}
    for pair in pairs:  # each pair once, from the side with the larger P (the first listed on a tie)
        key = (pair["suite"], pair[within], frozenset((pair["x"], pair["y"])))
        if key not in sides or _p(pair) > _p(sides[key]):
            sides[key] = pair
    out = []
    for pair in sides.values():
        p, low, high = pair["p"], pair["low"], pair["high"]
        now = min(seeds_of(pair, name) for name in (pair["x"], pair["y"]))
        entry = {"suite": pair["suite"], within: pair[within], "better": pair["x"], "worse": pair["y"],
                 "p": p, "low": low, "high": high, "seeds": now, "seeds_needed": None}
        if _missing(p):
            entry["status"] = "no estimate"
        elif now < 2:
            entry["status"] = "too few seeds"
        elif _missing(low):
            entry["status"] = "no interval"
        elif low > 0.5:
            entry["status"] = "resolved"
        else:
            entry["seeds_needed"] = seeds_to_resolve(p, low, now)
            entry["status"] = "tie" if entry["seeds_needed"] is None else "open"
        out.append(entry)
    order = {"resolved": 0, "open": 1, "tie": 2, "too few seeds": 3, "no interval": 4, "no estimate": 5}
    out.sort(key=lambda e: (e["suite"], e[within], order[e["status"]], e["seeds_needed"] or 0, -_p(e)))
    return out


def needed_text(entry: dict[str, Any]) -> str:
    """The last column of the resolution table."""
    status = entry["status"]
    if status == "open":
        needed = entry["seeds_needed"]
        return f"more than {MAX_SEEDS} seeds" if needed > MAX_SEEDS else f"~{needed} seeds"
    return {
        "resolved": "resolved",
        "tie": "tie (P near 1/2)",
        "too few seeds": "too few seeds (a row has 1)",
        "no interval": "no interval (one run per route)",
        "no estimate": "no estimate (P undefined)",
    }[status]


#: Share of pairs of identical rows whose 95% interval excludes 1/2, by seeds a row, measured with
#: ``null_resolved_rate(seeds, draws=2000, resamples=1000)`` (+-0.006): the nominal rate is 0.05, and a
#: percentile bootstrap of a few runs a route is too narrow, the more so the fewer runs. A seed count
#: between two measured ones takes the rate of the smaller (the larger rate).
NULL_RESOLVED_95 = {2: 0.157, 3: 0.103, 5: 0.069, 10: 0.059}
#: The statuses of pairs that could have been called resolved (the others have no usable interval).
_DECIDABLE = ("resolved", "open", "tie")


def null_resolved_rate(seeds: int, draws: int, resamples: int, seed: int = 0, confidence: float = 0.95,
                       routes: int = 3) -> float:
    """The share of ``draws`` pairs of rows from one distribution (``routes`` routes, a route effect of
    one unit and run noise of one unit, ``seeds`` runs a route each) whose P(X > Y) interval excludes
    1/2: how often the report calls identical rows resolved (the nominal rate is ``1 - confidence``)."""
    rng = np.random.default_rng(seed)
    called = 0
    for _ in range(draws):
        effect = {str(r): rng.normal(0.0, 1.0) for r in range(routes)}
        x = {r: list(mean + rng.normal(0.0, 1.0, seeds)) for r, mean in effect.items()}
        y = {r: list(mean + rng.normal(0.0, 1.0, seeds)) for r, mean in effect.items()}
        _, low, high = probability_of_improvement(x, y, confidence=confidence, n_resamples=resamples, seed=0)
        called += low > 0.5 or high < 0.5
    return called / draws


def null_rate(seeds: int, confidence: float) -> float:
    """The share of identical pairs at ``seeds`` a row that the report calls resolved: measured at 95%
    (:data:`NULL_RESOLVED_95`), else the nominal ``1 - confidence``."""
    measured = [n for n in NULL_RESOLVED_95 if n <= seeds]
    if round(confidence, 4) != 0.95 or not measured:
        return 1 - confidence
    return NULL_RESOLVED_95[max(measured)]


def chance_text(entries: Sequence[dict[str, Any]], confidence: float) -> str:
    """How many of a table's resolved pairs chance alone would give, were every row alike: the reader's
    guard against reading one resolved pair among many as a finding. Counts the pairs that could be
    resolved (not those without a usable interval), each at :func:`null_rate` of its seeds."""
    decidable = [e for e in entries if e["status"] in _DECIDABLE]
    resolved = sum(e["status"] == "resolved" for e in decidable)
    rates = {e["seeds"]: null_rate(e["seeds"], confidence) for e in decidable}
    expected = sum(rates[e["seeds"]] for e in decidable)
    note = ""
    if any(rate != 1 - confidence for rate in rates.values()):
        listed = ", ".join(f"{rates[seeds]:.3f} at {seeds} seeds" for seeds in sorted(rates))
        note = (f", at the rate measured for identical rows ({listed}; nominal {1 - confidence:.2f}: a "
                "bootstrap of a few runs is too narrow)")
    return (f"{resolved} of these {len(decidable)} decidable pairs are resolved; were every row alike, about "
            f"{expected:.1f} would be by chance at {confidence:.0%}{note}.")


def resolution_caption(confidence: float, within: str = "head",
                       entries: Sequence[dict[str, Any]] = ()) -> str:
    """The caption of a resolution table over pairs that share ``within`` (see :func:`resolution_rows`),
    with :func:`chance_text` when its ``entries`` are given."""
    chance = f" {chance_text(entries, confidence)}" if entries else ""
    return (f"Each pair of rows with the same {within} once, the better first; seeds: the fewer of the two "
            f"rows'. Resolved: the "
            f"{confidence:.0%} interval of P(better > worse) lies above 1/2. Otherwise: the seeds per row that "
            "would resolve it if P stayed where it is and its interval narrowed as 1/sqrt(seeds) (a rough guide, "
            f"not a power analysis: P moves as seeds are added); tie: P, as printed, within {TIE:g} of 1/2, "
            "where that rule gives no useful number: this board does not tell the rows apart, and only a P "
            "that moves away from 1/2 with more seeds would." + chance)
