"""Which pairs of rows a board resolves at its confidence level, and roughly what budget would resolve the rest.

A pair is *resolved* when the interval of P(better > worse) lies wholly above 1/2. For an *open* pair the
report gives the seeds per row that would resolve it if P stayed where it is and the interval's lower
half-width narrowed as 1/sqrt(seeds), the usual scaling of a bootstrap interval over independent runs:

    seeds_needed = ceil(seeds * ((p - low) / (p - 1/2)) ** 2)

A rough guide to the budget, not a power analysis: P itself moves as seeds are added (a bimodal row's
P can go either way). A pair whose P is within :data:`TIE` of 1/2 is a *tie*: no affordable budget
separates it, and more seeds would only confirm that.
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


def resolution_rows(pairs: Sequence[dict[str, Any]], rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One entry per unordered pair of ``pairs`` (``pairwise_improvements``), oriented so that ``better``
    has P >= 1/2, with its status (resolved, open, tie, no interval) and, for an open pair, the seeds per
    row that would resolve it. Resolved pairs come first, then open ones by the seeds they need, then ties."""
    seeds = {(r["suite"], r["head"], r["encoder"]): int(r["seeds"]) for r in rows if not r.get("control")}
    out, seen = [], set()
    for pair in pairs:
        key = (pair["suite"], pair["head"], frozenset((pair["x"], pair["y"])))
        if key in seen or pair["p"] is None or math.isnan(pair["p"]) or pair["p"] < 0.5:
            continue  # each pair once, from the better row's side (P = 1/2 exactly: the first side listed)
        seen.add(key)
        p, low, high = pair["p"], pair["low"], pair["high"]
        now = min(seeds.get((pair["suite"], pair["head"], name), 0) for name in (pair["x"], pair["y"]))
        entry = {"suite": pair["suite"], "head": pair["head"], "better": pair["x"], "worse": pair["y"],
                 "p": p, "low": low, "high": high, "seeds": now, "seeds_needed": None}
        if low is None or math.isnan(low):
            entry["status"] = "no interval"
        elif low > 0.5:
            entry["status"] = "resolved"
        else:
            entry["seeds_needed"] = seeds_to_resolve(p, low, max(now, 1))
            entry["status"] = "tie" if entry["seeds_needed"] is None else "open"
        out.append(entry)
    order = {"resolved": 0, "open": 1, "tie": 2, "no interval": 3}
    out.sort(key=lambda e: (e["suite"], e["head"], order[e["status"]],
                            e["seeds_needed"] or 0, -e["p"]))
    return out


def needed_text(entry: dict[str, Any]) -> str:
    """The last column of the resolution table."""
    if entry["status"] == "resolved":
        return "resolved"
    if entry["status"] == "tie":
        return f"tie (|P - 1/2| < {TIE:g})"
    if entry["status"] == "no interval":
        return "no interval (one run per route)"
    needed = entry["seeds_needed"]
    return f"more than {MAX_SEEDS} seeds" if needed > MAX_SEEDS else f"~{needed} seeds"


def resolution_caption(confidence: float) -> str:
    return (f"Each pair of rows once, the better first. Resolved: the {confidence:.0%} interval of P(better > "
            "worse) lies above 1/2. Otherwise: the seeds per row that would resolve it if P stayed where it is "
            "and its interval narrowed as 1/sqrt(seeds) (a rough guide, not a power analysis: P moves as seeds "
            f"are added); tie: P within {TIE:g} of 1/2, which no affordable budget separates.")
