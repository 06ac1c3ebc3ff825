"""The report's figures (matplotlib, Agg backend), each written as PNG and SVG.

* ``curves[-<head>]``: learning curves per encoder (reward, steps and lane invasions per episode; the
  median over seeds of each run's moving average, with the min-max band over seeds: the paper's Fig. 5);
* ``heads-heatmap``: encoder x head of the normalised best smoothed reward (the paper's Fig. 4);
* ``heads-auc``: encoder x head of the normalised AUC with its interval, on the fixed random-to-state scale;
* ``e2e-vs-frozen``: the end-to-end encoder's reward curve against the frozen ones, per head (Fig. 6);
* ``reward-iqm``: each entry's reward IQM with its stratified-bootstrap interval (the robust view);
* ``probe-vs-score``: paper-view reward against linear-probe R^2, when results have probes.
"""

from __future__ import annotations

import re
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: never open a window, work without a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import scipy.stats  # noqa: E402

from offenc_bench.report.aggregate import Entry, Settings  # noqa: E402
from offenc_bench.report.stats import best_smoothed, median_curve, median_curve_over_steps, run_window  # noqa: E402

#: Per-episode metrics the learning curves show, with their axis titles.
CURVE_METRICS = (
    ("reward", "reward per episode"),
    ("steps", "steps per episode"),
    ("lane_invasions", "lane invasions per episode"),
)
# Stable SVG ids and no timestamp, so a rerun over the same results writes the same files.
_RC = {"svg.hashsalt": "offenc-bench", "font.size": 9, "axes.spines.top": False, "axes.spines.right": False}
_SVG_METADATA = {"Date": None, "Creator": "offenc-bench"}


@dataclass(frozen=True)
class Figure:
    """A written figure: its name (file stem), title, caption and the two files."""

    name: str
    title: str
    caption: str
    png: Path
    svg: Path


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", text).strip("-") or "x"


def _colours(entries: Sequence[Entry]) -> dict[str, tuple]:
    """One colour per encoder name, the same in every figure."""
    names = sorted({e.encoder for e in entries})
    cmap = plt.get_cmap("tab10" if len(names) <= 10 else "tab20")
    return {name: cmap(i % cmap.N) for i, name in enumerate(names)}


def _save(fig: plt.Figure, out: Path, name: str, title: str, caption: str) -> Figure:
    out.mkdir(parents=True, exist_ok=True)
    png, svg = out / f"{name}.png", out / f"{name}.svg"
    fig.savefig(png, dpi=130, bbox_inches="tight")
    fig.savefig(svg, bbox_inches="tight", metadata=_SVG_METADATA)
    plt.close(fig)
    return Figure(name, title, caption, png, svg)


def _window(entry: Entry, settings: Settings) -> int:
    # the run's own window, so a curve's last smoothed point is the run's leaderboard cell
    return run_window(min(len(run.episodes) for run in entry.runs), settings.window)


def _curve(entry: Entry, metric: str, settings: Settings) -> dict[str, np.ndarray]:
    curves = [[float(e[metric]) for e in run.episodes] for run in entry.runs]
    return median_curve(curves, _window(entry, settings))


def _groups(entries: Sequence[Entry]) -> dict[tuple[str, str], list[Entry]]:
    """Entries by suite and head; controls are not a group of their own (they are drawn as references)."""
    groups: dict[tuple[str, str], list[Entry]] = defaultdict(list)
    for entry in entries:
        if not entry.control:
            groups[(entry.suite, entry.head)].append(entry)
    return dict(sorted(groups.items()))


def _controls(entries: Sequence[Entry], suite: str) -> list[Entry]:
    return [e for e in entries if e.control and e.suite == suite]


def learning_curves(entries: Sequence[Entry], out: Path, settings: Settings) -> list[Figure]:
    """One figure per suite x head: three panels, one line per encoder (median over seeds, min-max band)."""
    colours, figures = _colours(entries), []
    groups = _groups(entries)
    suites = {s for s, _ in groups}
    for (suite, head), group in groups.items():
        fig, axes = plt.subplots(1, len(CURVE_METRICS), figsize=(12.5, 3.6), layout="constrained")
        for ax, (metric, label) in zip(axes, CURVE_METRICS, strict=True):
            for entry in [*sorted(group, key=lambda e: e.encoder), *_controls(entries, suite)]:
                curve = _curve(entry, metric, settings)
                colour = "black" if entry.control else colours[entry.encoder]
                ax.plot(
                    curve["episode"],
                    curve["median"],
                    color=colour,
                    lw=1.6,
                    ls="--" if entry.control else "-",
                    label=f"{entry.label}{f' {entry.head}' if entry.control else ''} "
                          f"({len(entry.seeds)} seed{'s' if len(entry.seeds) != 1 else ''})",
                )
                if len(entry.runs) > 1:
                    ax.fill_between(
                        curve["episode"], curve["low"], curve["high"], color=colour, alpha=0.18, lw=0
                    )
            ax.set_xlabel("training episode")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        axes[0].legend(loc="best", fontsize=8, frameon=False)
        fig.suptitle(f"Learning curves, head {head}" + (f" (suite {suite})" if len(suites) > 1 else ""))
        name = (
            "curves"
            if len(groups) == 1
            else f"curves-{_slug(head)}" + (f"-{_slug(suite)}" if len(suites) > 1 else "")
        )
        figures.append(
            _save(
                fig,
                out,
                name,
                f"Learning curves: head {head}",
                "Median over seeds of each run's moving average (window: the paper view's "
                "window), with the min-max band over seeds; runs cut to the shortest one. "
                "Dashed black: control rows (never ranked). The paper's Fig. 5.",
            )
        )
    return figures


def reward_vs_env_steps(entries: Sequence[Entry], out: Path, settings: Settings) -> list[Figure]:
    """One figure per suite: every row's smoothed reward against env steps (the budget's axis), controls
    dashed, so a reader sees where the state control converges and whether the pixel rows still move."""
    colours, figures = _colours(entries), []
    suites = sorted({e.suite for e in entries})
    for suite in suites:
        group = sorted((e for e in entries if e.suite == suite), key=lambda e: (e.control, e.name))
        fig, ax = plt.subplots(figsize=(7.5, 4.2), layout="constrained")
        for entry in group:
            runs = [[(e["steps"], e["reward"]) for e in run.episodes] for run in entry.runs]
            curve = median_curve_over_steps(runs, _window(entry, settings))
            colour = "black" if entry.control else colours[entry.encoder]
            style = "--" if entry.control else ("-" if entry.head.endswith("_s") else ":")
            ax.plot(curve["env_steps"], curve["median"], color=colour, ls=style, lw=1.6,
                    label=f"{entry.label} {entry.head} ({len(entry.seeds)} seed{'s' if len(entry.seeds) != 1 else ''})")
            if len(entry.runs) > 1:
                ax.fill_between(curve["env_steps"], curve["low"], curve["high"], color=colour, alpha=0.12, lw=0)
        ax.set_xlabel("env steps (all envs)")
        ax.set_ylabel("episode reward (moving average)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=7, frameon=False)
        ax.set_title("Reward against env steps" + (f" (suite {suite})" if len(suites) > 1 else ""))
        name = "reward-vs-steps" + (f"-{_slug(suite)}" if len(suites) > 1 else "")
        figures.append(_save(
            fig, out, name, "Reward against env steps",
            "Per run, each episode's moving-average reward (the paper view's window) at the env steps when it "
            "ended; median over seeds on a common grid, min-max band. Dashed black: control rows.",
        ))
    return figures


@dataclass(frozen=True)
class _Grid:
    """One suite's encoder x head heatmap: its entries (controls left out), rows, columns and the suffixes
    its title and file name carry when the report holds several suites."""

    group: list[Entry]
    encoders: list[str]
    heads: list[str]
    title_suffix: str
    name_suffix: str

    def cell(self, entry: Entry) -> tuple[int, int]:
        return self.encoders.index(entry.encoder), self.heads.index(entry.head)


def _grids(entries: Sequence[Entry]) -> list[_Grid]:
    """Per suite with at least two encoder x head cells, its :class:`_Grid`."""
    suites = sorted({e.suite for e in entries})
    out = []
    for suite in suites:
        group = [e for e in entries if e.suite == suite and not e.control]
        encoders, heads = sorted({e.encoder for e in group}), sorted({e.head for e in group})
        if len(encoders) * len(heads) >= 2:
            several = len(suites) > 1
            out.append(_Grid(group, encoders, heads, f" ({suite})" if several else "",
                             f"-{_slug(suite)}" if several else ""))
    return out


def _draw_heatmap(colour: np.ndarray, text: np.ndarray, encoders: list[str], heads: list[str], title: str,
                  label: str) -> plt.Figure:
    """An encoder x head grid coloured by ``colour`` (0..1; NaN: no runs), each cell captioned by ``text``."""
    fig, ax = plt.subplots(figsize=(1.6 + 1.25 * len(heads), 1.2 + 0.55 * len(encoders)), layout="constrained")
    image = ax.imshow(np.ma.masked_invalid(colour), cmap="viridis", vmin=0, vmax=1, aspect="auto")
    for i in range(len(encoders)):
        for j in range(len(heads)):
            light = not np.isnan(colour[i, j]) and colour[i, j] < 0.6
            ax.text(j, i, text[i, j] or "no runs", ha="center", va="center", fontsize=8,
                    color="white" if light else "black")
    ax.set_xticks(range(len(heads)), heads, rotation=30, ha="right")
    ax.set_yticks(range(len(encoders)), encoders)
    ax.set_xlabel("head")
    ax.set_ylabel("encoder")
    fig.colorbar(image, ax=ax, label=label)
    ax.set_title(title)
    return fig


def heads_heatmap(entries: Sequence[Entry], out: Path, settings: Settings) -> list[Figure]:
    """Encoder x head of the best smoothed reward, normalised to 0..1 over the suite (the paper's Fig. 4)."""
    figures = []
    for grid in _grids(entries):
        best = np.full((len(grid.encoders), len(grid.heads)), np.nan)
        for entry in grid.group:
            curve = _curve(entry, "reward", settings)["median"]
            best[grid.cell(entry)] = best_smoothed(curve, _window(entry, settings))
        low, high = np.nanmin(best), np.nanmax(best)
        norm = (best - low) / (high - low) if high > low else np.where(np.isnan(best), np.nan, 1.0)
        text = np.full(best.shape, "", dtype=object)
        for (i, j), value in np.ndenumerate(best):
            if not np.isnan(value):
                text[i, j] = f"{norm[i, j]:.2f}\n({value:.1f})"
        fig = _draw_heatmap(norm, text, grid.encoders, grid.heads, "Best smoothed reward" + grid.title_suffix,
                            "normalised best reward")
        figures.append(
            _save(
                fig,
                out,
                "heads-heatmap" + grid.name_suffix,
                "Head ablation: normalised best reward",
                "Per encoder x head: the maximum of the median smoothed reward curve over full "
                "windows only (the curve's first points average a handful of episodes), min-max "
                "normalised over the suite (1 = best cell; raw reward in brackets). The paper's "
                "Fig. 4.",
            )
        )
    return figures


def heads_auc_heatmap(entries: Sequence[Entry], out: Path, settings: Settings) -> list[Figure]:
    """Encoder x head of the normalised AUC (the board's ranking metric) on the fixed scale random 0, state
    1, with each cell's interval: unlike the min-max heatmap, a grid of cells that all sit at the floor
    stays dark."""
    figures = []
    for grid in _grids(entries):
        if not any(e.auc is not None for e in grid.group):
            continue
        value = np.full((len(grid.encoders), len(grid.heads)), np.nan)
        text = np.full(value.shape, "", dtype=object)
        for entry in grid.group:
            cell = grid.cell(entry)
            if entry.auc is None:
                text[cell] = "no AUC"
                continue
            value[cell] = entry.auc.value
            band = "" if np.isnan(entry.auc.low) else f"\n[{entry.auc.low:.2f}, {entry.auc.high:.2f}]"
            text[cell] = f"{entry.auc.value:.2f}{band}"
        fig = _draw_heatmap(np.clip(value, 0, 1), text, grid.encoders, grid.heads,
                            "Normalised AUC" + grid.title_suffix, "normalised AUC (random 0, state 1)")
        figures.append(
            _save(
                fig,
                out,
                "heads-auc" + grid.name_suffix,
                "Head ablation: normalised AUC",
                "Per encoder x head: the area under the reward-vs-env-steps curve, normalised per route "
                "between the suite's random row with the same head (0; the first random row where that "
                "head has none) and its state control of the same head size (1); IQM over runs x routes "
                f"with its {settings.confidence:.0%} stratified-bootstrap interval in brackets. Colours on "
                "that fixed scale (clipped to 0..1), not min-max: the board's ranking metric, beside the "
                "paper's Fig. 4. With a random row per head each column has its own zero, so a column "
                "compares encoders and a cell says how far the encoder lifts that head above the random "
                "encoder; cells of a row are not on one scale. The Head resolution table compares the "
                "heads themselves, on their rewards.",
            )
        )
    return figures


def e2e_vs_frozen(entries: Sequence[Entry], out: Path, settings: Settings) -> list[Figure]:
    """Per head with an ``e2e`` entry and a frozen one: their reward curves together (the paper's Fig. 6)."""
    colours = _colours(entries)
    panels = [
        (key, group)
        for key, group in _groups(entries).items()
        if any(e.role == "baseline" for e in group) and any(e.role != "baseline" for e in group)
    ]
    if not panels:
        return []
    # a grid of at most three panels a row, so six heads stay readable on a page
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(4.6 * cols + 1.8, 3.4 * rows), layout="constrained", squeeze=False
    )
    legend: dict[str, object] = {}  # one legend for the figure: an encoder has one colour everywhere
    for ax, ((suite, head), group) in zip(axes.flat, panels, strict=False):
        for entry in sorted(group, key=lambda e: (e.role != "baseline", e.encoder)):
            curve = _curve(entry, "reward", settings)
            e2e = entry.role == "baseline"
            colour = "black" if e2e else colours[entry.encoder]
            label = f"{entry.encoder}" + (" (end-to-end)" if e2e else " (frozen)")
            [line] = ax.plot(
                curve["episode"], curve["median"], color=colour, lw=2.2 if e2e else 1.4, ls="--" if e2e else "-"
            )
            legend.setdefault(label, line)
            if len(entry.runs) > 1:
                ax.fill_between(curve["episode"], curve["low"], curve["high"], color=colour, alpha=0.12, lw=0)
        ax.set_title(f"head {head}" + (f" ({suite})" if len({s for (s, _), _ in panels}) > 1 else ""))
        ax.set_xlabel("training episode")
        ax.set_ylabel("reward per episode")
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    labels = sorted(legend, key=lambda label: (not label.endswith("(end-to-end)"), label))
    fig.legend([legend[label] for label in labels], labels, loc="outside right upper", fontsize=8,
               frameon=False)
    fig.suptitle("End-to-end vs frozen encoders")
    return [
        _save(
            fig,
            out,
            "e2e-vs-frozen",
            "End-to-end vs frozen encoders",
            "Reward curves (median over seeds of the moving average, min-max band) of the encoder "
            "trained by the RL loss (dashed) and the frozen ones, per head. The paper's Fig. 6.",
        )
    ]


def reward_iqm(entries: Sequence[Entry], out: Path, settings: Settings) -> list[Figure]:
    """Each entry's reward IQM over runs x routes with its stratified-bootstrap interval."""
    if not entries:
        return []
    colours = _colours(entries)
    ordered = sorted(entries, key=lambda e: (np.nan_to_num(e.reward_iqm.value, nan=-np.inf), e.name))
    multi = len({e.suite for e in entries}) > 1
    fig, ax = plt.subplots(figsize=(7.0, 0.9 + 0.38 * len(ordered)), layout="constrained")
    for y, entry in enumerate(ordered):
        value, low, high = entry.reward_iqm.value, entry.reward_iqm.low, entry.reward_iqm.high
        if not np.isnan(low):
            ax.plot(
                [low, high], [y, y], color=colours[entry.encoder], lw=5, alpha=0.45, solid_capstyle="butt"
            )
        ax.plot([value], [y], "o", color=colours[entry.encoder], ms=6)
    ax.set_yticks(range(len(ordered)), [(f"{e.suite}: " if multi else "") + e.name + (" (control)" if e.control
                                        else "") for e in ordered])
    ax.set_xlabel(f"reward IQM over runs x routes ({settings.confidence:.0%} stratified bootstrap CI)")
    ax.grid(axis="x", alpha=0.3)
    ax.set_title("Robust view: interquartile mean reward")
    return [
        _save(
            fig,
            out,
            "reward-iqm",
            "Reward IQM with confidence intervals",
            "Interquartile mean of the per-run, per-route last-window reward, with "
            f"{settings.confidence:.0%} "
            "percentile intervals from a bootstrap that resamples runs within each route (no bar: one run "
            "per route).",
        )
    ]


def probe_vs_score(entries: Sequence[Entry], out: Path, settings: Settings) -> list[Figure]:
    """Paper-view reward against the probe R^2 of the tap each head reads; one point per entry."""
    points = [e for e in entries if e.probe_tap in e.probe]
    if not points:
        return []
    colours = _colours(entries)
    fig, ax = plt.subplots(figsize=(6.2, 4.4), layout="constrained")
    markers = {head: "osD^v<>p*h"[i % 10] for i, head in enumerate(sorted({e.head for e in points}))}
    for entry in points:
        x, y = entry.probe[entry.probe_tap], entry.last["reward"]
        ax.scatter([x], [y], color=colours[entry.encoder], marker=markers[entry.head], s=46, zorder=3)
        ax.annotate(entry.name, (x, y), textcoords="offset points", xytext=(5, 4), fontsize=7.5)
    for head, marker in markers.items():
        ax.scatter([], [], color="grey", marker=marker, label=head)
    # The probe's reference rows (same clips): a probe R^2 reads only between them.
    for name, value in _probe_references(points).items():
        ax.axvline(value, color="grey", linestyle=":" if name == "pixels" else "--", linewidth=1)
        ax.annotate(f"{name} (reference)", (value, 1), xycoords=("data", "axes fraction"), rotation=90,
                    fontsize=7, color="grey", va="top", ha="right")
    ax.legend(title="head", fontsize=8, frameon=False, loc="best")
    ax.set_xlabel("probe $R^2$ of the head's input tap (mean over targets)")
    ax.set_ylabel("reward (paper view)")
    ax.grid(alpha=0.3)
    title = "RL score vs representation quality"
    if len(points) >= 3:  # a rank correlation says how well R^2 orders the entries, without a line fit
        rho = scipy.stats.spearmanr(
            [e.probe[e.probe_tap] for e in points], [e.last["reward"] for e in points]
        )
        title += f" (Spearman rho {rho.statistic:.2f}, {len(points)} entries)"
    ax.set_title(title)
    return [
        _save(
            fig,
            out,
            "probe-vs-score",
            "RL score vs probe R^2",
            "Each entry's paper-view reward against the held-out linear-probe R^2 (median over runs) of "
            "the feature tap its head reads (the result's head_tap); the title gives "
            "Spearman's rank correlation over the entries. Grey lines: the probe's reference rows on the "
            "same clips (raw pixels dotted, the backbone trained on the targets dashed), mean over targets.",
        )
    ]


def _probe_references(entries: Sequence[Entry]) -> dict[str, float]:
    """Mean R^2 over targets of each reference row the entries' probes carry (the first found; its
    first tap)."""
    for entry in entries:
        for run in entry.runs:
            references = (run.probe or {}).get("references") or {}
            if references:
                first_taps = {name: next(iter(ref["r2"].values())) for name, ref in references.items()
                              if "r2" in ref}  # not the untrained backbone's diagnostics
                return {name: float(np.mean([v for k, v in scores.items() if k != "ridge"]))
                        for name, scores in first_taps.items()}
    return {}


def write_figures(entries: Sequence[Entry], out: Path, settings: Settings) -> list[Figure]:
    """Every figure the entries support, written under ``out``."""
    with plt.rc_context(_RC):
        figures = []
        for make in (learning_curves, reward_vs_env_steps, heads_heatmap, heads_auc_heatmap, e2e_vs_frozen,
                     reward_iqm, probe_vs_score):
            figures.extend(make(entries, out, settings))
    return figures
