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


#: Measured share of pairs of identical rows (3 routes, a route effect and run noise) whose interval
#: excludes 1/2, at 3 seeds a row, 1,000 resamples (0.060 at 5 and 10 seeds): see
#: tests/test_report_resolution.py::test_identical_rows_are_rarely_called_resolved.
NULL_RESOLVED_AT_3_SEEDS = 0.085


def chance_text(entries: Sequence[dict[str, Any]], confidence: float) -> str:
    """How many of a table's resolved pairs chance alone would give: the reader's guard against reading
    one resolved pair among many as a finding."""
    count, resolved = len(entries), sum(e["status"] == "resolved" for e in entries)
    expected = count * (1 - confidence)
    few = any(2 <= e["seeds"] <= 3 for e in entries)
    return (f"{resolved} of these {count} pairs are resolved; were every row alike, about {expected:.1f} would "
            f"be by chance at {confidence:.0%}" + (
                f" (more with 3 seeds a row, where the interval is optimistic: measured "
                f"{NULL_RESOLVED_AT_3_SEEDS:.3f} of identical pairs resolved, about "
                f"{count * NULL_RESOLVED_AT_3_SEEDS:.1f} here)" if few else "") + ".")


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
