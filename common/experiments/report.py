"""``report.md`` of an experiment: how it was made (preset, seeds, network, budget), our numbers as means
with 95% intervals beside the paper's, rankings only where intervals separate, the paper's claims
checked one by one, the plots, and every run's training and evaluation cost."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from disastervc.common.evaluation.report import METRIC_LABELS, format_number, markdown_table
from disastervc.common.experiments.budget import estimate
from disastervc.common.experiments.claims import check_claims, format_interval, single_outcome_rows
from disastervc.common.experiments.plans import DISPLAY_NAMES
from disastervc.common.experiments.ranking import ranking_lines
from disastervc.common.experiments.reference import (
    PAPER_T,
    TextFigure,
    setting_is_papers,
    table1_row,
    table2_cell,
    text_figures,
)
from disastervc.common.experiments.results import ExperimentResult, Row
from disastervc.common.sim.core import PAPER_METRICS
from disastervc.common.sim.scene import load_scene

TITLES = {
    "main": "Main comparison of the six algorithms (section 6.3 at U = 2, P = 250, snr0 = 15 dB)",
    "ablation": "Ablation study (section 6.1, Table 1)",
    "heads-bk": "Heads H of MHRA and replay passes b_K of RER (section 6.2, Table 2)",
    "pois": "Impact of the number of PoIs P (section 6.3.1, Fig 4)",
    "uvs": "Impact of the number of UVs U (section 6.3.2, Fig 5)",
    "snr": "Impact of the SNR threshold snr0 (section 6.3.3, Fig 6)",
}
TABLE_METRICS = PAPER_METRICS
"""The four metrics the paper tabulates (eqs 4-7); energy is reported beside them."""
NOT_RUN = "not run at this preset"
ARCHITECTURE_TEXT = {
    "ego": "`ego` (beyond the paper: every UV reads a crop centred on itself and a global view through shared "
           "encoders, MHRA and pixel control on top; common/models/ego.py)",
    "paper": "`paper` (section 4.2's 3D CNN over the whole grid, factorised policy; common/models/network.py)",
}
MODE_TEXT = {"sampled": "sampled actions", "greedy": "greedy actions (the most likely action)"}


def format_value(value: float, metric: str) -> str:
    return format_number(value, 1 if metric == "energy_kj" else 3)


def _paper(value: float | None, metric: str = "xi") -> str:
    return "—" if value is None else format_value(value, metric)


def episode_slots(result: ExperimentResult) -> int:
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


def architecture_line(result: ExperimentResult) -> str:
    names = sorted({run.spec.architecture or "not recorded" for run in result.runs if run.spec.learned})
    if not names:
        return "- Network: none (no learned rows)"
    return "- Network of every learned number: " + "; ".join(ARCHITECTURE_TEXT.get(n, f"`{n}`") for n in names)


def _budget_lines(result: ExperimentResult) -> list[str]:
    preset = result.preset
    plan = [row.spec for row in result.rows]
    lines = [f"- Budget: {estimate(plan, preset).statement(preset)}."]
    if preset.budget_note:
        lines.append(f"- Why this budget: {preset.budget_note}")
    return lines


def _header(result: ExperimentResult) -> list[str]:
    preset, machine = result.preset, result.machine
    gpu = f", GPU {machine['gpu']}" if "gpu" in machine else ""
    overrides = ", ".join(f"{k}={v}" for k, v in preset.overrides.items()) or "none"
    seeds = sorted({run.spec.seed for run in result.runs if run.spec.seed is not None})
    return [
        f"# {TITLES[result.experiment]}", "",
        f"- Command: `{result.command}`",
        f"- Preset: **{preset.name}** ({preset.description}); {preset.env_steps:,} env steps per training run, "
        f"{preset.seeds} training seed(s) per learned row ({', '.join(map(str, seeds)) or 'none'}), "
        f"{preset.eval_episodes} evaluation episodes per policy and mode (seeds {result.eval_seed} to "
        f"{result.eval_seed + preset.eval_episodes - 1}, the same for every policy), learned policies evaluated "
        f"with {' and '.join(MODE_TEXT[m] for m in preset.eval_modes)}, planners once; T = {episode_slots(result)} "
        f"slots, serviced radius {_service_radii(result)}, {preset.actors} actor(s), algorithm overrides of every "
        f"learned run: {overrides}",
        architecture_line(result),
        *_budget_lines(result),
        f"- Machine: {machine['cpu_count']} CPU(s), {machine['platform']}, Python {machine['python']}, "
        f"torch {machine['torch']}, device {machine['device']}{gpu}",
        f"- Started {result.started_utc}; wall time {result.wall_s:,.1f} s for {len(result.runs)} run(s)",
        *(f"- {note}" for note in result.notes), "",
        "## How to read this", "",
        "Each of our cells is a mean and its 95% interval, `mean [low, high]`: the mean over the training seeds "
        "of each seed's mean over the evaluation episodes, and a bootstrap that resamples the seeds and then the "
        "episodes within each seed (common/experiments/stats.py). A row with one seed has an interval over "
        "episodes only, which understates the spread of training. Algorithms are ranked only where their "
        "intervals separate; overlapping intervals are \"not resolved\". The paper's numbers are means over 50 "
        "episodes after far longer training. zeta, sigma, kappa, xi are eqs 4-7 (higher is better except sigma); "
        "energy is the UVs' total e_T in kJ."
        + (" **At the smoke and cpu presets the learned algorithms are far from converged**, so their numbers "
           "say what this budget reaches, not how good the algorithms are at convergence; only the paper preset "
           "is meant to be set against the paper's values." if preset.name != "paper" else ""), "",
    ]


def _mismatch_note(result: ExperimentResult) -> list[str]:
    setting = result.runs[0].spec.setting
    if setting_is_papers(setting, episode_slots(result)):
        return []
    ours = ", ".join(f"{k} = {v:g}" for k, v in setting.items() if k in ("P", "U", "snr0"))
    return [f"The paper's numbers are for P = 250, U = 2, snr0 = 15 dB, T = {PAPER_T}; this preset ran {ours}, "
            f"T = {episode_slots(result)} on `{result.runs[0].spec.scene}`, so the columns sit side by side for the "
            "layout, not for comparison.", ""]


def _side_by_side(result: ExperimentResult, paper_of: Callable[[Row], dict[str, float] | None]) -> list[str]:
    lines: list[str] = []
    for mode in result.modes:
        headers = ["row"]
        for metric in TABLE_METRICS:
            headers += [f"{metric} ours", f"{metric} paper"]
        headers.append("energy kJ ours")
        rows = []
        for row in result.rows:
            paper = paper_of(row) or {}
            cells = [row.label if row.learned else f"{row.label} (planner)"]
            for metric in TABLE_METRICS:
                cells += [format_interval(row.interval(mode, metric), metric), _paper(paper.get(metric), metric)]
            cells.append(format_interval(row.interval(mode, "energy_kj"), "energy_kj"))
            rows.append(cells)
        lines += [f"### Learned policies with {MODE_TEXT[mode]}", "",
                  markdown_table(headers, rows, align_right=[False] + [True] * (len(headers) - 1)), ""]
    return lines


def _rankings(result: ExperimentResult, rows: list[Row], title: str) -> list[str]:
    lines = [f"### {title}", ""]
    for mode in result.modes:
        lines += [f"xi, {MODE_TEXT[mode]}:", "", *ranking_lines(rows, mode, "xi"), ""]
        single = single_outcome_rows(rows, mode)
        if single:
            lines += [f"{'; '.join(single)}: one training seed and the same outcome in every {mode} episode, so "
                      "their intervals are points and these ranks compare single roll-outs; the claims below do "
                      "not count them as resolved.", ""]
    return lines


def _main_tables(result: ExperimentResult) -> list[str]:
    def paper_of(row: Row) -> dict[str, float] | None:
        return table1_row("DRL-DisasterVC(3D)") if row.spec.algo == "drl-disastervc" else None

    return ["## Results", "", *_mismatch_note(result), *_side_by_side(result, paper_of),
            "The paper gives the baselines at this setting only as curves (Figs 4-6); DRL-DisasterVC(3D)'s "
            "numbers are Table 1's full model (Table 2's H = 4, b_K = 3 cell is within 0.003 of it).", "",
            *_rankings(result, result.rows, "Ranking (only where intervals separate)")]


def _ablation_tables(result: ExperimentResult) -> list[str]:
    return ["## Results", "", *_mismatch_note(result), *_side_by_side(result, lambda row: table1_row(row.label)),
            *_rankings(result, result.rows, "Ranking (only where intervals separate)")]


def _heads_bk_tables(result: ExperimentResult) -> list[str]:
    heads = sorted({int(row.setting["H"]) for row in result.rows})
    b_ks = sorted({int(row.setting["b_K"]) for row in result.rows})
    by_key = {(int(r.setting["H"]), int(r.setting["b_K"])): r for r in result.rows}
    lines = ["## Results", "", *_mismatch_note(result),
             f"Ran {len(by_key)} cell(s) of H in {{{', '.join(map(str, heads))}}} x b_K in "
             f"{{{', '.join(map(str, b_ks))}}} ({result.preset.heads_bk_design} design; the paper: H in "
             "{1, 2, 4, 8, 16} x b_K in {1, 2, 3, 4}); \"—\" is a cell not run. Cells: ours (paper); Table 2 has "
             "no energy.", ""]
    for mode in result.modes:
        for metric in (*TABLE_METRICS, "energy_kj"):
            rows = []
            for b_k in b_ks:
                cells = [f"b_K = {b_k}"]
                for h in heads:
                    paper = table2_cell(h, b_k) or {}
                    cell = by_key.get((h, b_k))
                    cells.append("—" if cell is None else f"{format_interval(cell.interval(mode, metric), metric)} "
                                                         f"({_paper(paper.get(metric), metric)})")
                rows.append(cells)
            lines += [f"### {METRIC_LABELS[metric]}, {MODE_TEXT[mode]}", "",
                      markdown_table(["", *[f"H = {h}" for h in heads]], rows, [False] + [True] * len(heads)), ""]
    return lines + _rankings(result, result.rows, "Ranking of the cells (only where intervals separate)")


def _sweep_tables(result: ExperimentResult) -> list[str]:
    variable = result.sweep_variable
    assert variable is not None
    values = sorted({row.setting[variable] for row in result.rows})
    labels = list(dict.fromkeys(row.label for row in result.rows))
    fixed = {k: v for k, v in result.runs[0].spec.setting.items() if k != variable}
    lines = ["## Results", "", f"{variable} in {{{', '.join(f'{v:g}' for v in values)}}}, with "
             + ", ".join(f"{k} = {v:g}" for k, v in fixed.items()) + f", T = {episode_slots(result)}.", ""]
    for mode in result.modes:
        for metric in (*TABLE_METRICS, "energy_kj"):
            rows = []
            for label in labels:
                cells = [label]
                for value in values:
                    row = result.row(label, **{variable: value})
                    cells.append("—" if row is None else format_interval(row.interval(mode, metric), metric))
                rows.append(cells)
            lines += [f"### {METRIC_LABELS[metric]}, {MODE_TEXT[mode]}", "",
                      markdown_table(["algorithm", *[f"{variable} = {v:g}" for v in values]], rows,
                                     [False] + [True] * len(values)), ""]
    for value in values:
        point = [row for row in result.rows if row.setting[variable] == value]
        lines += _rankings(result, point, f"Ranking at {variable} = {value:g} (only where intervals separate)")
    return lines + _text_figure_section(result, variable)


def _figure_rows(figure: TextFigure, result: ExperimentResult, variable: str) -> list[list[str]]:
    rows = []
    mode = result.modes[0]
    for key, paper_value in figure.values.items():
        algo_label, statistic = (key[:-4], "max") if key.endswith("_max") else (key, "")
        metric = figure.metric or "xi"
        if figure.is_point:
            matched = [row for row in result.rows if row.label == algo_label and figure.matches(row.setting)]
            ours = format_interval(matched[0].interval(mode, metric), metric) if matched else NOT_RUN
        else:
            means = [row.interval(mode, metric).mean for row in result.rows if row.label == algo_label]
            ours = f"{format_value(max(means), metric)} (max over our {variable} grid)" if means else NOT_RUN
        rows.append([figure.setting_text, f"{figure.metric_text}{' ' + statistic if statistic else ''}",
                     algo_label, _paper(paper_value, metric), ours, figure.note])
    ours_mean = _sweep_mean_xi(result, DISPLAY_NAMES["drl-disastervc"], mode)
    for baseline, fraction in figure.improvement_over.items():
        base_mean = _sweep_mean_xi(result, baseline, mode)
        if ours_mean is None or base_mean is None:
            ours = NOT_RUN
        elif base_mean > 0:
            ours = f"{100 * (ours_mean / base_mean - 1):+.0f}%"
        else:
            ours = f"undefined: {baseline}'s mean xi is 0"
        rows.append([figure.setting_text, figure.metric_text, f"over {baseline}", f"{100 * fraction:+.0f}%",
                     ours, "ours: mean xi over the grid / baseline's - 1"])
    return rows


def _sweep_mean_xi(result: ExperimentResult, label: str, mode: str) -> float | None:
    values = [row.interval(mode, "xi").mean for row in result.rows if row.label == label]
    return sum(values) / len(values) if values else None


def _text_figure_section(result: ExperimentResult, variable: str) -> list[str]:
    rows = [row for figure in text_figures(variable) for row in _figure_rows(figure, result, variable)]
    return ["## The paper's numbers quoted in its text", "",
            "Figs 4-6 are plots; these are the numbers section 6.3 states. Ours (learned policies with "
            f"{MODE_TEXT[result.modes[0]]}) is filled in where a run had the same P, U and snr0 (the paper's T is "
            f"{PAPER_T}, ours {episode_slots(result)}).", "",
            markdown_table(["setting", "metric", "algorithm", "paper", "ours", "note"], rows), ""]


def _claims_section(result: ExperimentResult) -> list[str]:
    rows = [[check.claim, check.mode, f"**{check.verdict}**", check.why] for check in check_claims(result)]
    return ["## The paper's claims, one by one", "",
            "Each claim in each evaluation mode: **holds** (every comparison resolved the paper's way, or its number "
            "inside our interval at the paper's setting), **does not hold** (one resolved the other way, or the "
            "number outside), **not resolved** at this budget (intervals overlap, or the setting was not run; "
            "the reason says which). Orderings are checked at whatever setting ran; quoted values only at the "
            f"paper's P, U, snr0 and T = {PAPER_T}.", "",
            markdown_table(["claim", "mode", "verdict", "why"], rows), ""]


def _trajectory_section(result: ExperimentResult, folder: Path) -> list[str]:
    if not result.trajectories:
        return []
    lines = ["## Trajectories (as the paper's Figure 3)", "",
             "Evaluation episode 0 of the learned row with the highest mean xi (sampled actions; its best seed) "
             "beside SP (GA)'s, drawn from the training runs' checkpoints after the runs.", ""]
    for picture in result.trajectories:
        seed = f", training seed {picture['seed']}" if picture.get("seed") is not None else ""
        numbers = ", ".join(f"{name} {format_value(float(picture[name]), name)}"
                            for name in ("zeta", "xi", "energy_kj"))
        lines += [f"![{picture['label']}{seed}: {numbers}]({picture['path']})", ""]
    return lines


def _runs_table(result: ExperimentResult, folder: Path) -> list[str]:
    rows = []
    for run in result.runs:
        train = run.train or {}
        overrides = ", ".join(f"{k}={v}" for k, v in run.spec.algo_overrides.items()) or "—"
        run_dir = Path(run.spec.run_dir) if run.spec.run_dir else None
        if run_dir is not None and run_dir.is_relative_to(folder):
            run_dir = run_dir.relative_to(folder)
        rows.append([run.spec.describe(), run.spec.algo, run.spec.architecture or "—", overrides,
                     f"{train['env_steps']:,}" if train else "—", str(train.get("updates", "—")),
                     f"{train['wall_s']:.1f}" if train else "—", f"{run.eval_wall_s:.1f}",
                     run_dir.as_posix() if run_dir is not None else "—"])
    return ["## Runs", "", markdown_table(["run", "algorithm", "network", "overrides", "env steps", "updates",
                                           "train s", "eval s", "run dir"], rows,
                                          [False, False, False, False, True, True, True, True, False]), ""]


BUILDERS = {"main": _main_tables, "ablation": _ablation_tables, "heads-bk": _heads_bk_tables,
            "pois": _sweep_tables, "uvs": _sweep_tables, "snr": _sweep_tables}


def render_report(result: ExperimentResult, plots: list[Path], folder: Path) -> str:
    lines = _header(result) + BUILDERS[result.experiment](result) + _claims_section(result)
    if plots:
        lines += ["## Plots", ""]
        for plot in plots:
            relative = plot.relative_to(folder) if plot.is_relative_to(folder) else plot
            lines += [f"![{plot.stem}]({relative.as_posix()})", ""]
    return "\n".join(lines + _trajectory_section(result, folder) + _runs_table(result, folder))


def write_report(result: ExperimentResult, path: Path, plots: list[Path]) -> Path:
    path.write_text(render_report(result, plots, path.parent))
    return path
