"""PNG plots of an experiment, drawn on ``matplotlib.figure.Figure`` objects (Agg, no pyplot state):

* sweeps: zeta, sigma, kappa, xi against the swept variable, one line per algorithm (Figs 4-6),
  with the points the paper's text quotes as stars;
* main and ablation: the four metrics as bars, the paper's value as a black tick where it has one;
* heads-bk: the four metrics against H, one line per b_K, ours solid, Table 2 dashed;
* learning curves: xi and zeta of the training episodes against env steps, one line per learned run
  (one figure per setting of a sweep).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from disastervc.common.experiments.reference import table1_row, table2_cell, text_figures
from disastervc.common.experiments.runner import CURVE_METRICS, ExperimentResult, RunResult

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


def sweep_plot(result: ExperimentResult, path: Path) -> Path:
    """Figs 4-6: each metric against the swept variable, one line (± std band) per algorithm."""
    variable = result.sweep_variable
    assert variable is not None
    labels = list(dict.fromkeys(run.spec.label for run in result.runs))
    title = f"{AXIS_NAMES[variable]} ({FIGURES[variable]} of the paper), {result.preset.name} preset"
    figure, axes = _grid_figure(title)
    quoted = [f for f in text_figures(variable) if f.is_point and f.metric in dict(GRID_METRICS)]
    for ax, (metric, name) in zip(axes, GRID_METRICS, strict=True):
        for index, label in enumerate(labels):
            runs = sorted((r for r in result.runs if r.spec.label == label), key=lambda r: r.spec.setting[variable])
            x = np.array([r.spec.setting[variable] for r in runs], dtype=float)
            mean = np.array([r.metrics[metric]["mean"] for r in runs])
            std = np.array([r.metrics[metric]["std"] for r in runs])
            # overlapping lines (untrained policies often tie) stay visible as nested markers
            ax.plot(x, mean, marker=MARKERS[index % len(MARKERS)], markersize=11 - index, linewidth=2.2 - 0.2 * index,
                    color=_colour(label, index), label=label)
            ax.fill_between(x, mean - std, mean + std, color=_colour(label, index), alpha=0.12, linewidth=0)
        grid = [run.spec.setting[variable] for run in result.runs]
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
    """Main and ablation: the four metrics as bars (± std), the paper's value as a black tick."""
    figure, axes = _grid_figure(f"{result.experiment} ({result.preset.name} preset): ours (bars) and "
                                "the paper (black ticks)")
    labels = [run.spec.label for run in result.runs]
    for ax, (metric, name) in zip(axes, GRID_METRICS, strict=True):
        x = np.arange(len(result.runs))
        means = [run.metrics[metric]["mean"] for run in result.runs]
        stds = [run.metrics[metric]["std"] for run in result.runs]
        ax.bar(x, means, yerr=stds, capsize=4, color=[_colour(label, i) for i, label in enumerate(labels)])
        for i, run in enumerate(result.runs):
            paper = _paper_row(result, run)
            if paper is not None:
                ax.hlines(paper[metric], i - 0.4, i + 0.4, colors="black", linewidth=2.5)
        ax.set_xticks(x, labels, rotation=20, ha="right", fontsize=9)
        shown = [v for v in means if v > 0] + [p[metric] for run in result.runs
                                               if (p := _paper_row(result, run)) is not None]
        if metric == "xi" and shown and max(shown) > LOG_SPREAD * min(shown):
            ax.set_yscale("log")  # xi spans orders of magnitude: on a linear axis the small bars vanish
            name += " (log scale)"
        ax.set_ylabel(name)
        ax.grid(axis="y", alpha=0.3)
    return _save(figure, path)


def _paper_row(result: ExperimentResult, run: RunResult) -> dict[str, float] | None:
    if result.experiment == "ablation":
        return table1_row(run.spec.label)
    return table1_row("DRL-DisasterVC(3D)") if run.spec.algo == "drl-disastervc" else None


def heads_bk_plot(result: ExperimentResult, path: Path) -> Path:
    """Table 2 as lines: each metric against H, one colour per b_K; ours solid, the paper's dashed."""
    figure, axes = _grid_figure(f"heads-bk ({result.preset.name} preset): ours solid, the paper dashed")
    b_ks = sorted({int(run.spec.setting["b_K"]) for run in result.runs})
    for ax, (metric, name) in zip(axes, GRID_METRICS, strict=True):
        for index, b_k in enumerate(b_ks):
            runs = sorted((r for r in result.runs if int(r.spec.setting["b_K"]) == b_k),
                          key=lambda r: r.spec.setting["H"])
            heads = [int(r.spec.setting["H"]) for r in runs]
            ax.plot(heads, [r.metrics[metric]["mean"] for r in runs], marker="o", color=f"C{index}",
                    label=f"ours b_K={b_k}")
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


def curves_plot(runs: list[RunResult], title: str, path: Path) -> Path | None:
    """xi and zeta of the training episodes against env steps, one line per learned run."""
    learned = [run for run in runs if run.curves]
    if not learned:
        return None
    figure = Figure(figsize=(12, 4.8), layout="constrained")
    axes = figure.subplots(1, len(CURVE_METRICS))
    figure.suptitle(f"{title}: mean of the latest 20 training episodes", fontsize=13)
    names = {"xi": "Energy efficiency ξ", "zeta": "Data collection ratio ζ"}
    for ax, metric in zip(np.atleast_1d(axes), CURVE_METRICS, strict=True):
        for index, run in enumerate(learned):
            points = np.asarray(run.curves.get(metric, []), dtype=float).reshape(-1, 2)
            ax.plot(points[:, 0], points[:, 1], marker="." if len(points) < 30 else None,
                    linestyle=("-", "--", ":")[index // len(OTHER_COLOURS) % 3],
                    color=_colour(run.spec.label, index), label=run.spec.label)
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
        written.append(sweep_plot(result, out / "metrics.png"))
        for value in sorted({run.spec.setting[variable] for run in result.runs}):
            runs = [run for run in result.runs if run.spec.setting[variable] == value]
            written.append(curves_plot(runs, f"Learning curves, {tag}, {variable} = {value:g}",
                                       out / f"curves-{variable}{value:g}.png"))
    else:
        written.append(heads_bk_plot(result, out / "metrics.png") if result.experiment == "heads-bk"
                       else bars_plot(result, out / "metrics.png"))
        written.append(curves_plot(result.runs, f"Learning curves, {tag}", out / "curves.png"))
    return [path for path in written if path is not None]


__all__ = ["bars_plot", "curves_plot", "heads_bk_plot", "sweep_plot", "write_plots"]
