"""The report's resolution section: which pairs of rows a board separates, and what budget would separate
the others (``offenc_bench.report.resolution``)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from report_synthetic import write_matrix

from offenc_bench.report.build import Settings, build_report
from offenc_bench.report.resolution import (
    MAX_SEEDS,
    NULL_RESOLVED_95,
    chance_text,
    needed_text,
    null_rate,
    null_resolved_rate,
    resolution_rows,
    seeds_to_resolve,
)


def pair(x, y, p, low, high, suite="s", head="avg2d_s"):
    return {"suite": suite, "head": head, "x": x, "y": y, "p": p, "low": low, "high": high}


def row(encoder, seeds, suite="s", head="avg2d_s", control=False):
    return {"suite": suite, "head": head, "encoder": encoder, "seeds": seeds, "control": control}


def test_seeds_to_resolve_scales_the_lower_half_width_as_one_over_root_seeds():
    # P 0.7 [0.5 - 0.1, ...] at 5 seeds: half-width 0.3 must shrink to 0.2: 5 * (0.3 / 0.2)^2 = 11.25 -> 12
    assert seeds_to_resolve(0.7, 0.4, 5) == 12
    # at that many seeds the lower end, 0.7 - 0.3 * sqrt(5 / 12), is above 1/2 (and one fewer is not)
    assert 0.7 - 0.3 * math.sqrt(5 / 12) > 0.5 > 0.7 - 0.3 * math.sqrt(5 / 11)
    # an interval that nearly clears 1/2 still needs at least one more seed
    assert seeds_to_resolve(0.8, 0.499, 5) == 6
    # P within 0.05 of 1/2 (as printed, 2 digits) is a tie: no seed count
    assert seeds_to_resolve(0.54, 0.2, 5) is None
    assert seeds_to_resolve(0.5466, 0.3, 5) is not None  # printed 0.55: not called a tie


def test_each_pair_once_from_the_better_side_with_its_status():
    pairs = [pair("a", "b", 0.9, 0.7, 1.0), pair("b", "a", 0.1, 0.0, 0.3),
             pair("a", "c", 0.7, 0.4, 0.9), pair("c", "a", 0.3, 0.1, 0.6),
             pair("b", "c", 0.48, 0.2, 0.7), pair("c", "b", 0.52, 0.3, 0.8)]
    rows = [row("a", 5), row("b", 5), row("c", 3), row("state", 5, control=True)]
    out = resolution_rows(pairs, rows)
    assert [(e["better"], e["worse"], e["status"]) for e in out] == [
        ("a", "b", "resolved"), ("a", "c", "open"), ("c", "b", "tie")]
    open_pair = out[1]
    assert open_pair["seeds"] == 3  # the fewer seeds of the two rows
    assert open_pair["seeds_needed"] == seeds_to_resolve(0.7, 0.4, 3) == 7
    assert [needed_text(e) for e in out] == ["resolved", "~7 seeds", "tie (P near 1/2)"]
    assert needed_text({**open_pair, "seeds_needed": MAX_SEEDS + 1}) == f"more than {MAX_SEEDS} seeds"


def test_pairs_of_other_heads_and_suites_stay_apart():
    pairs = [pair("a", "b", 0.9, 0.7, 1.0, head="h1"), pair("a", "b", 0.9, 0.6, 1.0, head="h2"),
             pair("b", "a", 0.1, 0.0, 0.3, head="h1")]
    out = resolution_rows(pairs, [row("a", 3, head="h1"), row("b", 3, head="h1"),
                                  row("a", 3, head="h2"), row("b", 3, head="h2")])
    assert [(e["head"], e["status"]) for e in out] == [("h1", "resolved"), ("h2", "resolved")]


def test_report_writes_the_section_in_every_format(tmp_path):
    runs = tmp_path / "runs"
    write_matrix(runs, encoders=("e2e", "moco", "vae"), heads=("avg2d_s",), seeds=(0, 1, 2), episodes=60)
    out = tmp_path / "report"
    build_report([runs], out, settings=Settings(resamples=200))
    document = json.loads((out / "leaderboard.json").read_text())
    entries = document["metadata"]["resolution"]
    assert len(entries) == 3  # 3 encoders: 3 unordered pairs
    assert all(e["p"] >= 0.5 and e["status"] in {"resolved", "open", "tie"} for e in entries)
    md = (out / "leaderboard.md").read_text()
    assert "## Resolution" in md and "1/sqrt(seeds)" in md
    resolved = sum(e["status"] == "resolved" for e in entries)
    expected = 3 * NULL_RESOLVED_95[3]  # 3 seeds a row
    assert f"{resolved} of these 3 decidable pairs are resolved; were every row alike, about {expected:.1f}" in md
    for e in entries:
        assert f"| {e['suite']} | avg2d_s | {e['better']} | {e['worse']} | {e['p']:.2f} [" in md
    html = (out / "index.html").read_text()
    section = html[html.index("<h2>Resolution</h2>"):]
    first = entries[0]
    assert (f"<td>{first['better']}</td><td>{first['worse']}</td><td class=\"num\">{first['p']:.2f} "
            f'<span class="ci">[{first["low"]:.2f}, {first["high"]:.2f}]</span>' in section.split("</table>")[0])
    assert section.split("</table>")[0].count("<tr>") == 1 + len(entries)  # the header and one row a pair


@pytest.mark.parametrize("low", [float("nan"), None])
def test_pairs_without_an_interval_are_named_so(low):
    out = resolution_rows([pair("a", "b", 0.8, low, low)], [row("a", 3), row("b", 3)])
    assert out[0]["status"] == "no interval" and needed_text(out[0]).startswith("no interval")


def test_no_pair_is_dropped():
    rows = [row("a", 3), row("b", 3), row("c", 1), row("d", 3)]
    pairs = [
        # P undefined on both sides (no route in common): kept, as no estimate
        pair("a", "b", float("nan"), float("nan"), float("nan")), pair("b", "a", float("nan"), 0.1, 0.2),
        # a row with one seed: its spread is not in the interval, so no verdict either way
        pair("c", "a", 0.95, 0.9, 1.0), pair("a", "c", 0.05, 0.0, 0.1),
        # both sides just under 1/2 (rounding): the larger is taken
        pair("a", "d", 0.4999, 0.2, 0.8), pair("d", "a", 0.4998, 0.2, 0.8),
    ]
    out = {frozenset((e["better"], e["worse"])): e for e in resolution_rows(pairs, rows)}
    assert len(out) == 3
    assert out[frozenset("ab")]["status"] == "no estimate"
    assert (out[frozenset("ac")]["status"], out[frozenset("ac")]["seeds"]) == ("too few seeds", 1)
    assert (out[frozenset("ad")]["better"], out[frozenset("ad")]["status"]) == ("a", "tie")


def test_head_pairs_are_counted_with_each_heads_seeds():
    # head pairs share the encoder: better/worse are heads, and the seeds are those of (head, encoder)
    pairs = [{"suite": "s", "encoder": "moco", "x": "avg2d_s", "y": "pro1d_s", "p": 0.7, "low": 0.4, "high": 0.9},
             {"suite": "s", "encoder": "moco", "x": "pro1d_s", "y": "avg2d_s", "p": 0.3, "low": 0.1, "high": 0.6}]
    rows = [row("moco", 5, head="avg2d_s"), row("moco", 3, head="pro1d_s"), row("random", 9, head="pro1d_s")]
    (entry,) = resolution_rows(pairs, rows, within="encoder")
    assert (entry["encoder"], entry["better"], entry["worse"], entry["seeds"]) == ("moco", "avg2d_s", "pro1d_s", 3)
    assert "head" not in entry and entry["status"] == "open"


def test_report_compares_the_heads_of_each_encoder(tmp_path):
    runs = tmp_path / "runs"
    # the synthetic heads differ in skill: avg2d_s > avg1d_s > pro1d_s (tests/report_synthetic.py)
    write_matrix(runs, encoders=("random", "moco"), heads=("avg2d_s", "avg1d_s", "pro1d_s"), seeds=(0, 1, 2),
                 episodes=60)
    out = tmp_path / "report"
    build_report([runs], out, settings=Settings(resamples=200))
    document = json.loads((out / "leaderboard.json").read_text())
    head_pairs = document["head_probability_of_improvement"]
    assert len(head_pairs) == 2 * 3 * 2  # 2 encoders x 3 heads x the 2 others
    assert {(p["encoder"], p["x"]) for p in head_pairs} >= {("moco", "avg2d_s"), ("random", "pro1d_s")}
    entries = document["metadata"]["head_resolution"]
    assert len(entries) == 2 * 3  # 3 unordered pairs of heads per encoder
    best = {(e["encoder"], frozenset((e["better"], e["worse"]))): e for e in entries}
    assert best[("moco", frozenset(("avg2d_s", "pro1d_s")))]["better"] == "avg2d_s"
    md = (out / "leaderboard.md").read_text()
    assert "## Probability of improvement between heads" in md and "### synthetic, encoder moco" in md
    assert "## Head resolution" in md and "| suite | encoder | better | worse |" in md
    for e in entries:
        assert f"| {e['suite']} | {e['encoder']} | {e['better']} | {e['worse']} | {e['p']:.2f} [" in md
    html = (out / "index.html").read_text()
    section = html[html.index("<h2>Head resolution</h2>"):].split("</table>")[0]
    assert "<th>encoder</th>" in section and section.count("<tr>") == 1 + len(entries)
    # encoder pairs keep their own section, per head
    assert len(document["metadata"]["resolution"]) == 3  # 1 pair of encoders x 3 heads


def test_identical_rows_are_called_resolved_at_about_the_measured_rate():
    """The interval's calibration under the null: two rows from one distribution are called resolved
    more often than the nominal 5% with few seeds, less so with more (the rates the captions use were
    measured with 2,000 draws; here 400, whose noise is +-0.012)."""
    few, more = null_resolved_rate(2, draws=400, resamples=500), null_resolved_rate(10, draws=400, resamples=500)
    assert few == pytest.approx(NULL_RESOLVED_95[2], abs=0.05)
    assert more == pytest.approx(NULL_RESOLVED_95[10], abs=0.03) and more < few
    # and a real difference of 1.5 run-noise sd is resolved nearly always at 5 seeds
    from offenc_bench.report.stats import probability_of_improvement

    rng = np.random.default_rng(7)
    routes = ("31", "35", "46")
    resolved = 0
    for _ in range(20):
        x = {r: list(rng.normal(-32.5, 1.0, 5)) for r in routes}
        y = {r: list(rng.normal(-34.0, 1.0, 5)) for r in routes}
        resolved += probability_of_improvement(x, y, n_resamples=500, seed=0)[1] > 0.5
    assert resolved >= 18


def test_the_caption_says_how_many_resolved_pairs_chance_would_give():
    entries = ([{"status": "resolved", "seeds": 20}] * 3 + [{"status": "open", "seeds": 20}] * 17
               + [{"status": "too few seeds", "seeds": 1}] * 4)  # never decidable: not counted
    assert chance_text(entries, 0.90) == ("3 of these 20 decidable pairs are resolved; were every row alike, "
                                          "about 2.0 would be by chance at 90%.")
    few = chance_text([{"status": "open", "seeds": 3}] * 20 + [{"status": "tie", "seeds": 4}] * 10, 0.95)
    assert few.startswith("0 of these 30 decidable pairs")
    assert f"about {30 * NULL_RESOLVED_95[3]:.1f} would be by chance at 95%" in few  # 4 seeds: 3's rate
    assert f"{NULL_RESOLVED_95[3]:.3f} at 3 seeds, {NULL_RESOLVED_95[3]:.3f} at 4 seeds" in few
    assert null_rate(3, 0.90) == pytest.approx(0.10) and null_rate(1, 0.95) == pytest.approx(0.05)
