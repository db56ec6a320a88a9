"""``report.md`` of an experiment: how it was made, our numbers (mean ± std) beside the paper's, the
plots, and every run's training and evaluation cost."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from disastervc.common.evaluation.report import METRIC_LABELS, format_number, markdown_table
from disastervc.common.experiments.plans import DISPLAY_NAMES
from disastervc.common.experiments.reference import (
    PAPER_T,
    TextFigure,
    setting_is_papers,
    table1_row,
    table2_cell,
    text_figures,
)
from disastervc.common.experiments.runner import ExperimentResult, RunResult
from disastervc.common.sim.scene import load_scene

TITLES = {
    "main": "Main comparison of the six algorithms (section 6.3 at U = 2, P = 250, snr0 = 15 dB)",
    "ablation": "Ablation study (section 6.1, Table 1)",
    "heads-bk": "Heads H of MHRA and replay passes b_K of RER (section 6.2, Table 2)",
    "pois": "Impact of the number of PoIs P (section 6.3.1, Fig 4)",
    "uvs": "Impact of the number of UVs U (section 6.3.2, Fig 5)",
    "snr": "Impact of the SNR threshold snr0 (section 6.3.3, Fig 6)",
}
TABLE_METRICS = ("zeta", "sigma", "kappa", "xi")
"""The four metrics the paper tabulates (eqs 4-7); energy is reported beside them."""
NOT_RUN = "not run at this preset"


def format_value(value: float, metric: str) -> str:
    return format_number(value, 1 if metric == "energy_kj" else 3)


def format_mean_std(summary: dict[str, float], metric: str) -> str:
    """``0.123 ± 0.045``: how every one of our numbers appears in the report."""
    return f"{format_value(summary['mean'], metric)} ± {format_value(summary['std'], metric)}"


def _paper(value: float | None, metric: str = "xi") -> str:
    return "—" if value is None else format_value(value, metric)


def _episode_slots(result: ExperimentResult) -> int:
    """T of the runs: the preset's where it sets one, else the first run's scene's own."""
    if result.preset.T is not None:
        return result.preset.T
    spec = result.runs[0].spec
    return int(load_scene(spec.scene).sim_params(**spec.sim_params).T)


def _service_radii(result: ExperimentResult) -> str:
    """The serviced-set radius in force over the runs (it follows snr0 unless a run sets it)."""
    radii = sorted({round(load_scene(run.spec.scene).sim_params(**run.spec.sim_params).resolved_service_radius_m, 1)
                    for run in result.runs})
    return f"{radii[0]:g} m" if len(radii) == 1 else f"{radii[0]:g}-{radii[-1]:g} m over the runs"


def _header(result: ExperimentResult) -> list[str]:
    preset, machine = result.preset, result.machine
    gpu = f", GPU {machine['gpu']}" if "gpu" in machine else ""
    overrides = ", ".join(f"{k}={v}" for k, v in preset.overrides.items()) or "none"
    return [
        f"# {TITLES[result.experiment]}", "",
        f"- Command: `{result.command}`",
        f"- Preset: **{preset.name}** ({preset.description}); {preset.env_steps:,} env steps per training run, "
        f"{preset.eval_episodes} evaluation episodes per run, T = {_episode_slots(result)} slots, "
        f"serviced radius {_service_radii(result)}, {preset.actors} actor(s), "
        f"algorithm overrides of every learned run: {overrides}",
        f"- Machine: {machine['cpu_count']} CPU(s), {machine['platform']}, Python {machine['python']}, "
        f"torch {machine['torch']}, device {machine['device']}{gpu}",
        f"- Started {result.started_utc}; wall time {result.wall_s:,.1f} s for {len(result.runs)} run(s)", "",
        "## How to read this", "",
        "Each cell of ours is the mean ± standard deviation over the evaluation episodes (actions sampled "
        "with a fixed seed for the learned algorithms) of one training run with one seed; the paper's are "
        "means over 50 episodes after far longer training. zeta, sigma, kappa, xi are eqs 4-7 (higher is better except "
        "sigma); energy is the UVs' total e_T in kJ."
        + (" **At the smoke and cpu presets the learned algorithms are far from converged** (a few hundred "
           "to 150k env steps, not millions), so their numbers say the pipeline works, not how good the "
           "algorithms are; only the paper preset is meant to be set against the paper." if preset.name != "paper"
           else ""), "",
    ]


def _mismatch_note(result: ExperimentResult) -> list[str]:
    setting = result.runs[0].spec.setting
    if setting_is_papers(setting, _episode_slots(result)):
        return []
    ours = ", ".join(f"{k} = {v:g}" for k, v in setting.items() if k in ("P", "U", "snr0"))
    return [f"The paper's numbers are for P = 250, U = 2, snr0 = 15 dB, T = {PAPER_T}; this preset ran {ours}, "
            f"T = {_episode_slots(result)} on `{result.runs[0].spec.scene}`, so the columns sit side by side for the "
            "layout, not for comparison.", ""]


def _side_by_side(result: ExperimentResult, paper_of: Any) -> list[str]:
    headers = ["run"]
    for metric in TABLE_METRICS:
        headers += [f"{metric} ours", f"{metric} paper"]
    headers.append("energy kJ ours")
    rows = []
    for run in result.runs:
        paper = paper_of(run) or {}
        row = [run.spec.label]
        for metric in TABLE_METRICS:
            row += [format_mean_std(run.metrics[metric], metric), _paper(paper.get(metric), metric)]
        row.append(format_mean_std(run.metrics["energy_kj"], "energy_kj"))
        rows.append(row)
    return [markdown_table(headers, rows, align_right=[False] + [True] * (len(headers) - 1)), ""]


def _main_tables(result: ExperimentResult) -> list[str]:
    def paper_of(run: RunResult) -> dict[str, float] | None:
        return table1_row("DRL-DisasterVC(3D)") if run.spec.algo == "drl-disastervc" else None

    return ["## Results", "", *_mismatch_note(result), *_side_by_side(result, paper_of),
            "The paper gives the baselines at this setting only as curves (Figs 4-6); DRL-DisasterVC(3D)'s "
            "numbers are Table 1's full model (Table 2's H = 4, b_K = 3 cell is within 0.003 of it).", ""]


def _ablation_tables(result: ExperimentResult) -> list[str]:
    return ["## Results", "", *_mismatch_note(result),
            *_side_by_side(result, lambda run: table1_row(run.spec.label))]


def _heads_bk_tables(result: ExperimentResult) -> list[str]:
    heads = sorted({int(run.spec.setting["H"]) for run in result.runs})
    b_ks = sorted({int(run.spec.setting["b_K"]) for run in result.runs})
    by_key = {(int(r.spec.setting["H"]), int(r.spec.setting["b_K"])): r for r in result.runs}
    lines = ["## Results", "", *_mismatch_note(result),
             f"Ran H in {{{', '.join(map(str, heads))}}} x b_K in {{{', '.join(map(str, b_ks))}}} "
             f"(the paper: H in {{1, 2, 4, 8, 16}} x b_K in {{1, 2, 3, 4}}). Cells: ours (paper); Table 2 has "
             "no energy.", ""]
    for metric in (*TABLE_METRICS, "energy_kj"):
        rows = []
        for b_k in b_ks:
            row = [f"b_K = {b_k}"]
            for h in heads:
                paper = table2_cell(h, b_k) or {}
                row.append(f"{format_mean_std(by_key[(h, b_k)].metrics[metric], metric)} "
                           f"({_paper(paper.get(metric), metric)})")
            rows.append(row)
        lines += [f"### {METRIC_LABELS[metric]}", "",
                  markdown_table(["", *[f"H = {h}" for h in heads]], rows, [False] + [True] * len(heads)), ""]
    return lines


def _sweep_tables(result: ExperimentResult) -> list[str]:
    variable = result.sweep_variable
    assert variable is not None
    values = sorted({run.spec.setting[variable] for run in result.runs})
    labels = list(dict.fromkeys(run.spec.label for run in result.runs))
    by_key = {(run.spec.label, run.spec.setting[variable]): run for run in result.runs}
    fixed = {k: v for k, v in result.runs[0].spec.setting.items() if k != variable}
    lines = ["## Results", "", f"{variable} in {{{', '.join(f'{v:g}' for v in values)}}}, with "
             + ", ".join(f"{k} = {v:g}" for k, v in fixed.items()) + f", T = {_episode_slots(result)}.", ""]
    for metric in (*TABLE_METRICS, "energy_kj"):
        rows = [[label, *[format_mean_std(by_key[(label, v)].metrics[metric], metric) if (label, v) in by_key
                          else "—" for v in values]] for label in labels]
        lines += [f"### {METRIC_LABELS[metric]}", "",
                  markdown_table(["algorithm", *[f"{variable} = {v:g}" for v in values]], rows,
                                 [False] + [True] * len(values)), ""]
    return lines + _text_figure_section(result, variable)


def _figure_rows(figure: TextFigure, result: ExperimentResult, variable: str) -> list[list[str]]:
    runs = [run for run in result.runs if figure.matches(run.spec.setting)] if figure.is_point else result.runs
    rows = []
    for key, paper_value in figure.values.items():
        algo_label, statistic = (key[:-4], "max") if key.endswith("_max") else (key, "")
        metric = figure.metric or "xi"
        means = [run.metrics[metric]["mean"] for run in runs if run.spec.label == algo_label]
        if figure.is_point:
            matched = [run for run in runs if run.spec.label == algo_label]
            ours = format_mean_std(matched[0].metrics[metric], metric) if matched else NOT_RUN
        else:
            ours = f"{format_value(max(means), metric)} (max over our {variable} grid)" if means else NOT_RUN
        rows.append([figure.setting_text, f"{figure.metric_text}{' ' + statistic if statistic else ''}",
                     algo_label, _paper(paper_value, metric), ours, figure.note])
    ours_mean = _sweep_mean_xi(result, DISPLAY_NAMES["drl-disastervc"])
    for baseline, fraction in figure.improvement_over.items():
        base_mean = _sweep_mean_xi(result, baseline)
        if ours_mean is None or base_mean is None:
            ours = NOT_RUN
        elif base_mean > 0:
            ours = f"{100 * (ours_mean / base_mean - 1):+.0f}%"
        else:
            ours = f"undefined: {baseline}'s mean xi is 0"

        rows.append([figure.setting_text, figure.metric_text, f"over {baseline}", f"{100 * fraction:+.0f}%",
                     ours, "ours: mean xi over the grid / baseline's - 1"])
    return rows


def _sweep_mean_xi(result: ExperimentResult, label: str) -> float | None:
    values = [run.metrics["xi"]["mean"] for run in result.runs if run.spec.label == label]
    return sum(values) / len(values) if values else None


def _text_figure_section(result: ExperimentResult, variable: str) -> list[str]:
    rows = [row for figure in text_figures(variable) for row in _figure_rows(figure, result, variable)]
    return ["## The paper's numbers quoted in its text", "",
            "Figs 4-6 are plots; these are the numbers section 6.3 states. Ours is filled in where a run "
            f"had the same P, U and snr0 (the paper's T is {PAPER_T}, ours {_episode_slots(result)}).", "",
            markdown_table(["setting", "metric", "algorithm", "paper", "ours", "note"], rows), ""]


def _runs_table(result: ExperimentResult, folder: Path) -> list[str]:
    rows = []
    for run in result.runs:
        train = run.train or {}
        overrides = ", ".join(f"{k}={v}" for k, v in run.spec.algo_overrides.items()) or "—"
        run_dir = Path(run.spec.run_dir) if run.spec.run_dir else None
        if run_dir is not None and run_dir.is_relative_to(folder):
            run_dir = run_dir.relative_to(folder)
        rows.append([run.spec.describe(), run.spec.algo, overrides,
                     f"{train['env_steps']:,}" if train else "—", str(train.get("updates", "—")),
                     f"{train['wall_s']:.1f}" if train else "—", f"{run.eval_wall_s:.1f}",
                     run_dir.as_posix() if run_dir is not None else "—"])
    return ["## Runs", "", markdown_table(["run", "algorithm", "overrides", "env steps", "updates", "train s",
                                           "eval s", "run dir"], rows,
                                          [False, False, False, True, True, True, True, False]), ""]


BUILDERS = {"main": _main_tables, "ablation": _ablation_tables, "heads-bk": _heads_bk_tables,
            "pois": _sweep_tables, "uvs": _sweep_tables, "snr": _sweep_tables}


def render_report(result: ExperimentResult, plots: list[Path], folder: Path) -> str:
    lines = _header(result) + BUILDERS[result.experiment](result)
    if plots:
        lines += ["## Plots", ""]
        for plot in plots:
            relative = plot.relative_to(folder) if plot.is_relative_to(folder) else plot
            lines += [f"![{plot.stem}]({relative.as_posix()})", ""]
    return "\n".join(lines + _runs_table(result, folder))


def write_report(result: ExperimentResult, path: Path, plots: list[Path]) -> Path:
    path.write_text(render_report(result, plots, path.parent))
    return path
