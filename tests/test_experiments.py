"""dvc-experiment: presets, plans, the paper's numbers, reports and plots, and every experiment's smoke
preset end to end through the CLI (the slow part: a minute or more each on two cores). The bootstrap,
the claims and the budget are tested without training in tests/test_experiment_stats.py."""

from __future__ import annotations

import json
import math
import re
import shutil
import signal
import struct
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner
from polling import alive, children, reap, wait_for

from disastervc.common.experiments.claims import format_interval
from disastervc.common.experiments.plans import (
    ABLATION_VARIANTS,
    PLANS,
    RunSpec,
    expand_seeds,
    plan_heads_bk,
    plan_pois,
)
from disastervc.common.experiments.presets import (
    ALL_ALGORITHMS,
    CPU,
    EXPERIMENTS,
    PAPER,
    PRESETS,
    SMOKE,
    CityShape,
    Preset,
    get_preset,
)
from disastervc.common.experiments.reference import load_reference, parse_text_figure, table2_cell, text_figures
from disastervc.common.experiments.report import NOT_RUN, render_report
from disastervc.common.experiments.runner import (
    Evaluation,
    ExperimentResult,
    ExperimentRun,
    ProgressLog,
    execute_plan,
    load_results,
    machine_info,
)
from disastervc.services.experiment.cli import main

METRICS = ("zeta", "sigma", "kappa", "xi", "energy_kj")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


# ---------------------------------------------------------------- presets and plans


def _preset(**changes) -> Preset:
    return SMOKE.replace(**changes)


@pytest.mark.parametrize("changes, message", [
    ({"env_steps": 0}, "env_steps"),
    ({"eval_episodes": 0}, "eval_episodes"),
    ({"poi_grid": ()}, "poi_grid must not be empty"),
    ({"heads_grid": (1, 1)}, "repeated"),
    ({"bk_grid": (0,)}, "bk_grid"),
    ({"T": 0}, "T must be"),
    ({"snr_grid_db": (float("nan"),)}, "snr_grid_db"),
    ({"actors": True}, "actors"),
])
def test_preset_validation_names_the_field(changes, message):
    with pytest.raises(ValueError, match=message):
        _preset(**changes)


def test_city_shape_and_unknown_preset_are_rejected():
    with pytest.raises(ValueError, match="workzone_m"):
        CityShape(workzone_m=(100.0, 0.0, 50.0))
    with pytest.raises(ValueError, match="unknown preset 'huge'; known: smoke, cpu, paper"):
        get_preset("huge")
    assert set(PRESETS) == {"smoke", "cpu", "paper"}


def test_paper_preset_has_the_papers_grids(tmp_path):
    assert PAPER.eval_episodes == 50 and PAPER.T is None and PAPER.scene == "city-earthquake"
    specs = plan_heads_bk(PAPER, tmp_path)
    assert {(s.algo_overrides["heads"], s.algo_overrides["b_K"]) for s in specs} == {
        (h, k) for h in (1, 2, 4, 8, 16) for k in (1, 2, 3, 4)}
    pois = plan_pois(PAPER, tmp_path)
    assert sorted({s.setting["P"] for s in pois}) == [175, 250, 325, 400, 475]
    assert {s.setting["U"] for s in pois} == {2} and {s.algo for s in pois} == set(ALL_ALGORITHMS)
    assert all(Path(s.scene).is_file() for s in pois)
    learned_dirs = [s.run_dir for s in pois if s.learned]
    assert len(set(learned_dirs)) == len(learned_dirs) == 20  # no two runs share a folder


def test_smoke_plans_are_small_and_ablation_removes_parts(tmp_path):
    sizes = {name: len(PLANS[name](SMOKE, tmp_path / name)) for name in EXPERIMENTS}
    assert sizes == {"main": 6, "ablation": 4, "heads-bk": 4, "pois": 12, "uvs": 12, "snr": 12}
    ablation = PLANS["ablation"](SMOKE, tmp_path / "a")
    assert [s.label for s in ablation] == [label for label, _ in ABLATION_VARIANTS]
    assert ablation[3].algo_overrides["use_pc"] is False and ablation[3].algo_overrides["use_mhra"] is False
    assert ablation[0].algo_overrides["batch_size"] == 30  # the preset's overrides reach every learned run
    assert all(s.sim_params == {"T": 20} for s in ablation)


# ---------------------------------------------------------------- the paper's numbers


def test_reference_data_holds_the_papers_tables():
    reference = load_reference()
    assert reference["table1_ablation"]["DRL-DisasterVC(3D)"] == [0.921, 0.108, 0.945, 1.440]
    assert table2_cell(4, 3) == {"zeta": 0.920, "sigma": 0.109, "kappa": 0.943, "xi": 1.437}
    assert table2_cell(3, 3) is None and table2_cell(4, 5) is None
    assert len(reference["text_figures"]) == 9


def test_text_figures_are_parsed_and_matched():
    point = parse_text_figure({"setting": "P=475, U=2, snr0=15", "metric": "xi", "DRL-DisasterVC(3D)": 2.07})
    assert point.fixed == {"P": 475.0, "U": 2.0, "snr0": 15.0} and point.is_point
    assert point.concerns("P") and not point.concerns("U") and not point.concerns("snr0")
    assert point.matches({"P": 475, "U": 2, "snr0": 15.0})
    assert not point.matches({"P": 475, "U": 4, "snr0": 15.0})
    claim = parse_text_figure({"setting": "U in [2,25], P=250", "metric": "xi", "SP_max": 0.7})
    assert claim.ranges == {"U": (2.0, 25.0)} and not claim.is_point and claim.concerns("U")
    assert not claim.matches({"P": 250, "U": 2, "snr0": 15.0})
    assert {f.setting_text for f in text_figures("snr0")} == {"snr0=17, U=2, P=250", "all snr0 in [13,17]"}
    assert len(text_figures("U")) == 5 and len(text_figures("P")) == 2


def _fake_run(label: str, algo: str, setting: dict, xi: float, scene: str = "city-earthquake") -> ExperimentRun:
    episodes = {name: [xi if name == "xi" else 0.5] * 3 for name in METRICS}
    spec = RunSpec(experiment="pois", label=label, algo=algo, scene=scene, setting=setting)
    modes = ("sampled", "greedy") if spec.learned else ("planned",)
    return ExperimentRun(spec=spec, evaluations={mode: Evaluation(mode, episodes, 0.0) for mode in modes}, train=None,
                     curves={})


def test_sweep_report_fills_in_the_paper_where_the_setting_matches(tmp_path):
    runs = [_fake_run(label, algo, {"P": p, "U": 2, "snr0": 15.0}, xi)
            for p in (175, 475) for label, algo, xi in (("DRL-DisasterVC(3D)", "drl-disastervc", 2.0 + p / 1000),
                                                        ("IMPACT", "impact", 1.0))]
    result = ExperimentResult(experiment="pois", preset=PAPER, command="dvc-experiment pois", started_utc="now",
                              machine=machine_info("cpu"), wall_s=1.0, runs=runs)
    report = render_report(result, [], tmp_path)
    line = next(row for row in report.splitlines() if row.startswith("| P=475, U=2, snr0=15 | xi"))
    ours = result.row("DRL-DisasterVC(3D)", P=475)
    assert "2.070" in line and format_interval(ours.interval("sampled", "xi"), "xi") in line  # paper 2.07, ours 2.475
    kappa = next(row for row in report.splitlines() if row.startswith("| P=475, U=2, snr0=15 | kappa"))
    assert "0.840" in kappa and "0.500 [0.500, 0.500]" in kappa
    assert NOT_RUN not in report  # every quoted point is at a setting we ran
    # the claim about P = 475 is read at the paper's T from the scene: 2.475 is outside 2.07; but every episode
    # of this one-seed row is the same, so the verdict is withheld and says what it would have been
    claim = next(row for row in report.splitlines() if row.startswith("| xi(P = 475) = 2.07"))
    assert "**not resolved**" in claim and "would be 'does not hold' by the intervals" in claim
    assert "xi, kappa outside our interval" in claim


def test_a_report_states_the_scenes_episode_length_where_the_preset_sets_none(tmp_path):
    setting = {"P": 250, "U": 2, "snr0": 15.0}
    for scene, slots in (("tiny", 60), ("city-earthquake", 400)):
        result = ExperimentResult(experiment="main", preset=PAPER, command="dvc-experiment main",
                                  started_utc="now", machine=machine_info("cpu"), wall_s=1.0,
                                  runs=[_fake_run("Random", "random", setting, 0.1, scene=scene)])
        report = render_report(result, [], tmp_path)
        assert f"T = {slots} slots" in report
        # the paper's P, U and snr0 on the tiny scene's 60 slots is not the paper's task
        assert ("side by side for the layout, not for comparison" in report) == (slots != 400)


# ---------------------------------------------------------------- the CLI's errors


@pytest.mark.parametrize("args, message", [
    (["bogus"], "Invalid value for '{main|ablation|heads-bk|pois|uvs|snr}'"),
    (["main", "--preset", "huge"], "Invalid value for '--preset'"),
    (["main", "--device", "gpu"], "expected cpu, cuda or cuda:N"),
    (["main", "--device", "cuda"], "torch sees no CUDA device"),
    (["main", "--env-steps", "0"], "Invalid value for '--env-steps'"),
    (["main", "--jobs", "0"], "Invalid value for '--jobs'"),
    (["main", "--seeds", "0"], "Invalid value for '--seeds'"),
])
def test_cli_usage_errors_are_clean(args, message, tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # as on a CPU-only build of torch
    result = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "out")])
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output
    assert not (tmp_path / "out" / "report.md").exists()


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_cli_dry_run_lists_the_cpu_presets_runs_and_budget(experiment, tmp_path):
    out = tmp_path / "never-made"
    result = CliRunner().invoke(main, [experiment, "--preset", "cpu", "--out", str(out), "--dry-run"])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    preset = CPU.for_experiment(experiment)
    runs = expand_seeds(PLANS[experiment](preset, tmp_path / "plan"), preset.seeds)
    listed = [re.sub(r"^\[\d+/\d+\] (train \+ evaluate|evaluate) ", "", line).split(": ~")[0] for line in lines[:-2]]
    assert listed == [spec.describe() for spec in runs]
    assert lines[-2].startswith(f"budget: {sum(s.learned for s in runs)} training run(s) of {preset.env_steps:,}")
    assert "h in all" in lines[-2] and lines[-1] == f"why: {preset.budget_note}"
    assert not out.exists()  # nothing trained, nothing written


def test_cli_unwritable_out_is_a_clean_error(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    result = CliRunner().invoke(main, ["main", "--out", str(blocker / "out")])
    assert result.exit_code == 2 and "cannot write to" in result.output and "Traceback" not in result.output


def test_cli_report_only_without_results_is_a_clean_error(tmp_path):
    result = CliRunner().invoke(main, ["main", "--report-only", "--out", str(tmp_path / "empty")])
    assert result.exit_code == 2 and "run the experiment first" in result.output
    assert "Traceback" not in result.output


# ---------------------------------------------------------------- end to end


@pytest.mark.slow
def test_parallel_jobs_give_the_same_numbers_as_serial(tmp_path):
    specs = [s for s in PLANS["main"](SMOKE, tmp_path) if s.algo in ("impala", "sp-ga", "random")]
    lines: list[str] = []
    serial = execute_plan(specs, SMOKE, jobs=1, log=lines.append)
    parallel = execute_plan(specs, SMOKE, jobs=2, log=lines.append)
    assert [r.metrics for r in serial] == [r.metrics for r in parallel]
    assert [r.curves for r in serial] == [r.curves for r in parallel] and serial[0].curves["xi"]
    assert [r.spec.label for r in parallel] == ["IMPALA", "SP", "Random"]
    assert any(line.startswith("[3/3] done") and "ETA" in line for line in lines)


def _png_size(path: Path) -> tuple[int, int]:
    header = path.read_bytes()[:24]
    assert header[:8] == PNG_MAGIC, f"{path} is not a PNG"
    return struct.unpack(">II", header[16:24])


PAPER_NUMBER_IN_REPORT = {"main": "1.440", "ablation": "1.355", "heads-bk": "1.437", "pois": "2.070",
                          "uvs": "0.540", "snr": "0.830"}
"""One of the paper's numbers each smoke report must show (Table 1, Table 2, the text of 6.3)."""
CLAIMS_IN_REPORT = {"main": ["beats all five baselines on xi"], "ablation": ["full model beats each ablated"],
                    "heads-bk": ["xi rises with b_K up to 3", "H = 4 is best"],
                    "pois": ["at every swept P", "xi(P = 475) = 2.07 and kappa = 0.84"],
                    "uvs": ["at every swept U", "xi(U = 10)", "energy at U = 6"],
                    "snr": ["at every swept snr0", "zeta(snr0 = 17)"]}
"""The paper's claims each report checks (issue 13's list)."""
NOT_RUN_AT_SMOKE = ("xi(P = 475) = 2.07 and kappa = 0.84", "xi(U = 10)", "energy at U = 6")
"""Claims at settings outside the smoke grids."""
SEEDS = {"main": None, "ablation": "1", "heads-bk": "1", "pois": "1", "uvs": "1", "snr": "1"}
"""--seeds per experiment: main runs the smoke preset's two seeds; the rest one, to stay within the time limit."""


def _check_run(run: dict, report: str) -> None:
    if run["spec"]["algo"] in ("sp-ga", "random"):
        assert run["train"] is None and run["curves"] == {} and set(run["evaluations"]) == {"planned"}
        return
    assert set(run["evaluations"]) == {"sampled", "greedy"}
    assert all(len(e["episodes"]["xi"]) == SMOKE.eval_episodes for e in run["evaluations"].values())
    assert run["train"]["env_steps"] >= SMOKE.env_steps and run["train"]["updates"] > 0
    assert (Path(run["spec"]["run_dir"]) / "checkpoints" / "latest.pth").is_file()
    assert Path(run["spec"]["run_dir"]).name == f"seed{run['spec']['seed']}"
    steps = [step for step, _ in run["curves"]["xi"]]
    assert len(steps) >= 3 and steps == sorted(steps) and steps[-1] <= run["train"]["env_steps"]


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_smoke_preset_end_to_end(experiment, tmp_path):
    out = tmp_path / experiment
    seeds = ["--seeds", SEEDS[experiment]] if SEEDS[experiment] else []
    result = CliRunner().invoke(main, [experiment, "--preset", "smoke", "--out", str(out), *seeds])
    assert result.exit_code == 0, result.output
    report = (out / "report.md").read_text()
    data = json.loads((out / "results.json").read_text())
    assert not (out / "partial-results.json").exists()  # kept only while the experiment runs
    command = f"dvc-experiment {experiment} --preset smoke --out {out} --device cpu --seed 0 --jobs 1"
    assert f"`{command}{' --seeds 1' if seeds else ''}`" in report
    assert PAPER_NUMBER_IN_REPORT[experiment] in report and "far from converged" in report
    assert "Network of every learned number: `ego`" in report and "serviced radius" in report
    assert "- Budget: " in report and "an estimate" in report
    n_seeds = int(SEEDS[experiment] or SMOKE.seeds)
    plan = PLANS[experiment](SMOKE, tmp_path / "plan")
    assert len(data["runs"]) == len(expand_seeds(plan, n_seeds)) and len(data["rows"]) == len(plan)
    for run in data["runs"]:
        _check_run(run, report)
    loaded = load_results(out / "results.json")
    for row in loaded.rows:  # every row's interval, in every mode, is in the report
        assert len(row.runs) == (n_seeds if row.learned else 1)
        for mode in ("sampled", "greedy"):
            for metric in METRICS:
                assert format_interval(row.interval(mode, metric), metric) in report, (row.label, mode, metric)
    claims = [line for line in report.splitlines() if line.startswith("| ") and "| **" in line]
    for claim in CLAIMS_IN_REPORT[experiment]:
        rows = [line for line in claims if claim in line]
        assert len(rows) == 2, claim  # sampled and greedy
        assert all(re.search(r"\| \*\*(holds|does not hold|not resolved)\*\* +\|", line) for line in rows), rows
        if claim in NOT_RUN_AT_SMOKE:
            assert all("**not resolved**" in line and "not run at" in line for line in rows), rows
    assert len(data["claims"]) == 2 * len(CLAIMS_IN_REPORT[experiment])
    assert all("not the paper's task" in c["why"] for c in data["claims"] if c["verdict"] != "not resolved")
    if experiment in ("main", "ablation"):  # each table row holds that row's own numbers, in column order
        for row in loaded.rows:
            name = row.label if row.learned else f"{row.label} (planner)"
            line = next(line for line in report.splitlines() if line.startswith(f"| {name} "))
            cells = [format_interval(row.interval("sampled", m), m) for m in METRICS]
            assert re.search(".*".join(re.escape(c) for c in cells), line), line
        assert "### Ranking (only where intervals separate)" in report and "- rank 1: **" in report
    pictures = re.findall(r"!\[[^\]]*\]\(([^)]+\.png)\)", report)
    plots = [p for p in pictures if not p.startswith("trajectory-")]  # those are listed from results.json
    # the whole report is a function of results.json (and the list of plots): nothing comes from elsewhere
    assert render_report(loaded, [out / p for p in plots], out) == report
    assert any(p.startswith("metrics") for p in plots) and any(p.startswith("curves") for p in plots)
    if experiment == "heads-bk":
        assert {"heatmap-sampled.png", "heatmap-greedy.png"} <= set(plots)
    if experiment == "main":  # Figure 3: the best learned row's episode 0 beside SP's
        drawn = {picture["algo"]: picture for picture in data["trajectories"]}
        assert "sp-ga" in drawn and len(drawn) == 2 and all(f"trajectory-{algo}.png" in pictures for algo in drawn)
        best = max((row for row in loaded.rows if row.learned), key=lambda r: r.interval("sampled", "xi").mean)
        assert best.spec.algo in drawn
    else:
        assert data["trajectories"] == []
    # --report-only renders the same report again from results.json, training nothing
    (out / "report.md").unlink()
    other = "ablation" if experiment != "ablation" else "main"
    wrong = CliRunner().invoke(main, [other, "--report-only", "--out", str(out)])
    assert wrong.exit_code == 2 and f"holds the {experiment!r} experiment" in wrong.output
    assert not (out / "report.md").exists()  # refused before writing anything
    if experiment in ("pois", "uvs"):  # a fresh clone has no generated cities (not committed): written again
        shutil.rmtree(out / "scenes")
    again = CliRunner().invoke(main, [experiment, "--report-only", "--out", str(out)])
    assert again.exit_code == 0, again.output
    assert (out / "report.md").read_text() == report
    assert json.loads((out / "results.json").read_text()) == data
    for plot in pictures:
        path = out / plot
        width, height = _png_size(path)
        assert width >= 800 and height >= 400 and path.stat().st_size > 20_000, plot


def test_parallel_jobs_draw_the_trajectory_pictures_and_print_progress_lines(tmp_path):
    # a fresh process, as dvc-experiment is: with --jobs 2 only the workers had registered the learned policies
    out = tmp_path / "main"
    command = Path(sys.executable).parent / "dvc-experiment"
    result = subprocess.run([str(command), "main", "--preset", "smoke", "--out", str(out), "--jobs", "2",
                             "--seeds", "1", "--train-progress"], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "trajectory pictures not drawn" not in result.stdout + result.stderr
    # no bars from parallel workers, but each training run's labelled line when it ends
    assert "\r" not in result.stderr
    assert re.search(r"^\[1/\d+\] DRL-DisasterVC\(3D\) .*: [\d,]+/[\d,]+ env steps \(100%\) \| ", result.stderr,
                     re.MULTILINE), result.stderr[-3000:]
    drawn = json.loads((out / "results.json").read_text())["trajectories"]
    assert len(drawn) == 2 and drawn[1]["algo"] == "sp-ga" and drawn[0]["algo"] != "sp-ga"
    assert all((out / entry["path"]).is_file() for entry in drawn)


def test_sigterm_stops_parallel_jobs_within_seconds_and_ends_the_workers(tmp_path):
    # SIGTERM reaches only the parent (a `kill`, a scheduler's stop): it must not wait for the runs in
    # flight, nor start the queued ones, and no worker may go on training after it
    out = tmp_path / "main"
    command = Path(sys.executable).parent / "dvc-experiment"
    stderr = (tmp_path / "stderr.txt").open("w")
    process = subprocess.Popen([str(command), "main", "--preset", "smoke", "--out", str(out), "--jobs", "2",
                                "--seeds", "1", "--env-steps", "5000000"], stdout=subprocess.DEVNULL, stderr=stderr,
                               stdin=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        wait_for(lambda: (out / "runs").is_dir(), 180, "a worker to start training", interval_s=0.2)
        workers = children(process.pid)
        assert len(workers) >= 2
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=60) == 130
        text = (tmp_path / "stderr.txt").read_text()
        assert "interrupted: no report written" in text and "--resume" in text
        # the workers are ended before the parent exits; the resource tracker follows once its pipe closes
        wait_for(lambda: not any(alive(pid) for pid in workers), 10, "the workers to end", interval_s=0.1)
        assert not (out / "report.md").exists()
    finally:
        reap(process, workers)
        stderr.close()


def test_the_eta_counts_what_parallel_workers_have_already_put_into_the_runs_in_flight():
    # four runs expected at 100 s each that take 200 s: two workers finish the first pair at t = 200 s
    # and the second at 400 s (the old ETA, elapsed x remaining / done, said 600 s at the first); one
    # worker finishes one every 200 s
    two = ProgressLog([], _preset(), lambda line: None, jobs=2)
    two.costs = [100.0] * 4
    assert math.isnan(two.eta_s(10.0))  # nothing finished: no pace yet
    two.done, two.done_cost, two.done_s = 1, 100.0, 200.0
    assert two.eta_s(200.0) == pytest.approx(200.0)  # the other run of the pair is done too, one pair to go
    two.done, two.done_cost, two.done_s = 2, 200.0, 400.0
    assert two.eta_s(200.0) == pytest.approx(200.0)
    two.done, two.done_cost, two.done_s = 3, 300.0, 600.0
    assert two.eta_s(400.0) == pytest.approx(0.0)  # the last run ends with it
    one = ProgressLog([], _preset(), lambda line: None, jobs=1)
    one.costs = [100.0] * 4
    one.done, one.done_cost, one.done_s = 1, 100.0, 200.0
    assert one.eta_s(200.0) == pytest.approx(600.0)
    one.done, one.done_cost, one.done_s = 4, 400.0, 800.0
    assert one.eta_s(800.0) == 0.0
