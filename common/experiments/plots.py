"""PNG plots of an experiment, drawn on ``matplotlib.figure.Figure`` objects (Agg, no pyplot state):

* sweeps: zeta, sigma, kappa, xi against the swept variable, one line per algorithm with its 95%
  interval band (Figs 4-6), one figure per evaluation mode, the points the paper's text quotes as stars;
* main and ablation: the four metrics as bars with 95% intervals (sampled and greedy side by side),
  the paper's value as a black tick where it has one;
* heads-bk: the H x b_K heat map of xi beside Table 2's, and the four metrics against H, one line per
  b_K, ours solid with bands, Table 2 dashed;
* learning curves: xi and zeta of the training episodes against env steps, per learned row the mean
  over its seeds with a band from the lowest to the highest seed (one figure per setting of a sweep).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from disastervc.common.evaluation.report import format_number
from disastervc.common.experiments.reference import table1_row, table2_cell, text_figures
from disastervc.common.experiments.results import ExperimentResult, ExperimentRun, Row
from disastervc.common.experiments.runner import CURVE_METRICS

GRID_METRICS = (("zeta", "Data collection ratio ζ"), ("sigma", "Dropout ratio σ"),
                ("kappa", "Geographical fairness κ"), ("xi", "Energy efficiency ξ"))
AXIS_NAMES = {"P": "No. of PoIs P", "U": "No. of UVs U", "snr0": "SNR threshold snr0 (dB)"}
COLOURS = {"DRL-DisasterVC(3D)": "tab:red", "IMPACT": "tab:blue", "IMPALA": "tab:green", "CA2C": "tab:orange",
           "SP": "tab:purple", "Random": "tab:gray"}
DPI = 110
FIGURES = {"P": "Fig 4", "U": "Fig 5", "snr0": "Fig 6"}
MARKERS = ("o", "s", "^", "D", "v", "P")


OTHER_COLOURS = ("tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive",
                 "tab:cyan", "black", "tab:gray")
"""For labels that are not an algorithm (ablation variants, H/b_K); no red, which is ours."""


LOG_SPREAD = 30.0
"""A bar chart's xi axis turns logarithmic when its largest value is this many times its smallest."""


def _colour(label: str, index: int) -> str:
    return COLOURS.get(label, OTHER_COLOURS[index % len(OTHER_COLOURS)])


def _grid_figure(title: str) -> tuple[Figure, np.ndarray]:
    figure = Figure(figsize=(11, 8), layout="constrained")
    axes = figure.subplots(2, 2)
    figure.suptitle(title, fontsize=13)
    return figure, axes.ravel()


def _save(figure: Figure, path: Path) -> Path:
    figure.savefig(path, dpi=DPI)
    return path


def _band(rows: list[Row], mode: str, metric: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    intervals = [row.interval(mode, metric) for row in rows]
    return (np.array([i.mean for i in intervals]), np.array([i.low for i in intervals]),
            np.array([i.high for i in intervals]))


def sweep_plot(result: ExperimentResult, path: Path, mode: str) -> Path:
    """Figs 4-6: each metric against the swept variable, one line per algorithm with its 95% interval band."""
    variable = result.sweep_variable
    assert variable is not None
    labels = list(dict.fromkeys(row.label for row in result.rows))
    title = (f"{AXIS_NAMES[variable]} ({FIGURES[variable]} of the paper), {result.preset.name} preset, "
             f"learned policies {mode}; bands: 95% intervals")
    figure, axes = _grid_figure(title)
    quoted = [f for f in text_figures(variable) if f.is_point and f.metric in dict(GRID_METRICS)]
    grid = [row.setting[variable] for row in result.rows]
    for ax, (metric, name) in zip(axes, GRID_METRICS, strict=True):
        for index, label in enumerate(labels):
            rows = sorted((r for r in result.rows if r.label == label), key=lambda r: r.setting[variable])
            x = np.array([r.setting[variable] for r in rows], dtype=float)
            mean, low, high = _band(rows, mode, metric)
            # overlapping lines (untrained policies often tie) stay visible as nested markers
            ax.plot(x, mean, marker=MARKERS[index % len(MARKERS)], markersize=11 - index, linewidth=2.2 - 0.2 * index,
                    color=_colour(label, index), label=label)
            ax.fill_between(x, low, high, color=_colour(label, index), alpha=0.15, linewidth=0)
        for figure_quote in (f for f in quoted if f.metric == metric):
            at = figure_quote.fixed.get(variable, np.nan)
            if not min(grid) <= at <= max(grid):
                continue  # a star far outside our grid would squash our lines
            for index, (label, value) in enumerate(figure_quote.values.items()):
                ax.plot([at], [value], marker="*", markersize=14,
                        linestyle="none", color=_colour(label, index), markeredgecolor="black",
                        label=f"paper: {label}")
        ax.set_xlabel(AXIS_NAMES[variable])
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    _legend_once(figure, axes)
    return _save(figure, path)


def _legend_once(figure: Figure, axes: np.ndarray) -> None:
    """One legend for the grid (lines repeat in every panel), below the plots."""
    handles, names = {}, []
    for ax in axes:
        for handle, name in zip(*ax.get_legend_handles_labels(), strict=True):
            if name not in handles:
                handles[name] = handle
                names.append(name)
    if handles:
        figure.legend([handles[n] for n in names], names, loc="outside lower center",
                      ncols=min(len(names), 4), fontsize=10)


def bars_plot(result: ExperimentResult, path: Path) -> Path:
    """Main and ablation: the four metrics as bars with 95% intervals, one bar per mode of a learned row
    (sampled solid, greedy hatched), one for a planner; the paper's value as a black tick."""
    modes = result.modes
    figure, axes = _grid_figure(f"{result.experiment} ({result.preset.name} preset): ours (bars, 95% intervals; "
                                f"{' / '.join(modes)} for learned rows) and the paper (black ticks)")
    rows = result.rows
    labels = [row.label for row in rows]
    width = 0.8 / len(modes)
    for ax, (metric, name) in zip(axes, GRID_METRICS, strict=True):
        shown: list[float] = []
        for i, row in enumerate(rows):
            row_modes = modes if row.learned else modes[:1]
            for j, mode in enumerate(row_modes):
                interval = row.interval(mode, metric)
                offset = (j - (len(row_modes) - 1) / 2) * width
                ax.bar(i + offset, interval.mean, width=width * 0.95, color=_colour(row.label, i),
                       hatch="//" if mode == "greedy" else None, edgecolor="black" if mode == "greedy" else None,
                       yerr=[[interval.mean - interval.low], [interval.high - interval.mean]], capsize=3)
                shown.append(interval.mean)
            paper = _paper_row(result, row)
            if paper is not None:
                ax.hlines(paper[metric], i - 0.4, i + 0.4, colors="black", linewidth=2.5)
                shown.append(paper[metric])
        ax.set_xticks(np.arange(len(rows)), labels, rotation=20, ha="right", fontsize=9)
        positive = [v for v in shown if v > 0]
        if metric == "xi" and positive and max(positive) > LOG_SPREAD * min(positive):
            ax.set_yscale("log")  # xi spans orders of magnitude: on a linear axis the small bars vanish
            name += " (log scale)"
        ax.set_ylabel(name)
        ax.grid(axis="y", alpha=0.3)
    return _save(figure, path)


def _paper_row(result: ExperimentResult, row: Row) -> dict[str, float] | None:
    if result.experiment == "ablation":
        return table1_row(row.label)
    return table1_row("DRL-DisasterVC(3D)") if row.spec.algo == "drl-disastervc" else None


def heads_bk_plot(result: ExperimentResult, path: Path, mode: str) -> Path:
    """Table 2 as lines: each metric against H, one colour per b_K (95% interval band); the paper dashed."""
    figure, axes = _grid_figure(f"heads-bk ({result.preset.name} preset, {mode}): ours solid with 95% "
                                "intervals, the paper dashed")
    b_ks = sorted({int(row.setting["b_K"]) for row in result.rows})
    for ax, (metric, name) in zip(axes, GRID_METRICS, strict=True):
        for index, b_k in enumerate(b_ks):
            rows = sorted((r for r in result.rows if int(r.setting["b_K"]) == b_k), key=lambda r: r.setting["H"])
            heads = [int(r.setting["H"]) for r in rows]
            mean, low, high = _band(rows, mode, metric)
            ax.plot(heads, mean, marker="o", color=f"C{index}", label=f"ours b_K={b_k}")
            ax.fill_between(heads, low, high, color=f"C{index}", alpha=0.15, linewidth=0)
            paper = [(h, cell[metric]) for h in (1, 2, 4, 8, 16) if (cell := table2_cell(h, b_k))]
            if paper:
                ax.plot(*zip(*paper, strict=True), linestyle="--", marker="x", color=f"C{index}",
                        label=f"paper b_K={b_k}")
        ax.set_xscale("log", base=2)
        ax.set_xticks([1, 2, 4, 8, 16], ["1", "2", "4", "8", "16"])
        ax.set_xlabel("Attention heads H")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    _legend_once(figure, axes)
    return _save(figure, path)


def heatmap_plot(result: ExperimentResult, path: Path, mode: str) -> Path:
    """Table 2 as the paper prints it: xi over H (columns) x b_K (rows), ours beside Table 2's; each cell of
    ours reads mean and [95% interval]; cells not run are blank."""
    heads = sorted({int(row.setting["H"]) for row in result.rows} | {1, 2, 4, 8, 16})
    b_ks = sorted({int(row.setting["b_K"]) for row in result.rows} | {1, 2, 3, 4})
    ours = np.full((len(b_ks), len(heads)), np.nan)
    paper = np.full_like(ours, np.nan)
    texts: dict[tuple[int, int], str] = {}
    for row in result.rows:
        i, j = b_ks.index(int(row.setting["b_K"])), heads.index(int(row.setting["H"]))
        interval = row.interval(mode, "xi")
        ours[i, j] = interval.mean
        texts[(i, j)] = (f"{format_number(interval.mean, 3)}\n[{format_number(interval.low, 3)}, "
                         f"{format_number(interval.high, 3)}]")
    for i, b_k in enumerate(b_ks):
        for j, h in enumerate(heads):
            if (cell := table2_cell(h, b_k)) is not None:
                paper[i, j] = cell["xi"]
    figure = Figure(figsize=(13, 5.2), layout="constrained")
    axes = figure.subplots(1, 2)
    figure.suptitle(f"Energy efficiency ξ over H x b_K ({result.preset.name} preset, {mode}; Table 2 beside)",
                    fontsize=13)
    for ax, values, title, cell_text in ((axes[0], ours, "ours: mean [95% interval]", texts),
                                         (axes[1], paper, "the paper (Table 2)", None)):
        image = ax.imshow(np.ma.masked_invalid(values), cmap="viridis", aspect="auto")
        figure.colorbar(image, ax=ax, shrink=0.85)
        for (i, j), value in np.ndenumerate(values):
            if np.isfinite(value):
                text = cell_text[(i, j)] if cell_text is not None else f"{value:.3f}"
                ax.text(j, i, text, ha="center", va="center", fontsize=8, color="white")
        ax.set_xticks(range(len(heads)), [f"H={h}" for h in heads])
        ax.set_yticks(range(len(b_ks)), [f"b_K={k}" for k in b_ks])
        ax.set_title(title)
    return _save(figure, path)


def _seed_band(runs: list[ExperimentRun], metric: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """The seeds' curves on a common env-step grid: (steps, mean, min, max); None without points."""
    curves = [np.asarray(run.curves.get(metric, []), dtype=float).reshape(-1, 2) for run in runs]
    curves = [c for c in curves if len(c)]
    if not curves:
        return None
    start, stop = max(c[0, 0] for c in curves), min(c[-1, 0] for c in curves)
    if len(curves) == 1 or stop <= start:
        c = curves[0]
        return c[:, 0], c[:, 1], c[:, 1], c[:, 1]
    steps = np.linspace(start, stop, 60)
    stacked = np.stack([np.interp(steps, c[:, 0], c[:, 1]) for c in curves])
    return steps, stacked.mean(axis=0), stacked.min(axis=0), stacked.max(axis=0)


def curves_plot(rows: list[Row], title: str, path: Path) -> Path | None:
    """xi and zeta of the training episodes against env steps: per learned row the mean over its seeds and
    a band from the lowest to the highest seed."""
    learned = [row for row in rows if row.learned and any(run.curves for run in row.runs)]
    if not learned:
        return None
    figure = Figure(figsize=(12, 4.8), layout="constrained")
    axes = figure.subplots(1, len(CURVE_METRICS))
    figure.suptitle(f"{title}: mean of the latest 20 training episodes; line: mean over seeds, band: "
                    "lowest to highest seed", fontsize=12)
    names = {"xi": "Energy efficiency ξ", "zeta": "Data collection ratio ζ"}
    for ax, metric in zip(np.atleast_1d(axes), CURVE_METRICS, strict=True):
        for index, row in enumerate(learned):
            band = _seed_band(row.runs, metric)
            if band is None:
                continue
            steps, mean, low, high = band
            colour = _colour(row.label, index)
            ax.plot(steps, mean, marker="." if len(steps) < 30 else None,
                    linestyle=("-", "--", ":")[index // len(OTHER_COLOURS) % 3], color=colour,
                    label=f"{row.label} ({len(row.runs)} seed{'s' if len(row.runs) != 1 else ''})")
            ax.fill_between(steps, low, high, color=colour, alpha=0.15, linewidth=0)
        ax.set_xlabel("Env steps (all envs)")
        ax.set_ylabel(names[metric])
        ax.grid(alpha=0.3)
    _legend_once(figure, np.atleast_1d(axes))
    return _save(figure, path)


def write_plots(result: ExperimentResult, out: Path) -> list[Path]:
    """Every plot of ``result`` into ``out``; returns the files written."""
    written: list[Path | None] = []
    tag = f"{result.experiment} ({result.preset.name} preset)"
    if result.sweep_variable is not None:
        variable = result.sweep_variable
        written += [sweep_plot(result, out / f"metrics-{mode}.png", mode) for mode in result.modes]
        for value in sorted({row.setting[variable] for row in result.rows}):
            rows = [row for row in result.rows if row.setting[variable] == value]
            written.append(curves_plot(rows, f"Learning curves, {tag}, {variable} = {value:g}",
                                       out / f"curves-{variable}{value:g}.png"))
    elif result.experiment == "heads-bk":
        written += [heatmap_plot(result, out / f"heatmap-{mode}.png", mode) for mode in result.modes]
        written += [heads_bk_plot(result, out / f"metrics-{mode}.png", mode) for mode in result.modes]
        written.append(curves_plot(result.rows, f"Learning curves, {tag}", out / "curves.png"))
    else:
        written.append(bars_plot(result, out / "metrics.png"))
        written.append(curves_plot(result.rows, f"Learning curves, {tag}", out / "curves.png"))
    return [path for path in written if path is not None]


__all__ = ["bars_plot", "curves_plot", "heads_bk_plot", "heatmap_plot", "sweep_plot", "write_plots"]
