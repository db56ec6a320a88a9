"""Experiment statistics without training anything: the two-stage bootstrap, rankings that claim only
resolved gaps, the paper's claims checked against made-up rows, the budget estimate of every preset, and
results.json's schema (old files refused with a message)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from disastervc.common.evaluation import METRIC_NAMES
from disastervc.common.experiments.budget import (
    ABOUT_TWO_HOURS_S,
    JOBS_2_OVER_ESTIMATE,
    TWO_HOURS_S,
    estimate,
    run_cost_s,
)
from disastervc.common.experiments.claims import FAILS, HOLDS, UNRESOLVED, check_claims, single_outcome_rows
from disastervc.common.experiments.plans import PLANS, RunSpec, expand_seeds, heads_bk_cells
from disastervc.common.experiments.presets import CPU, EXPERIMENTS, PAPER, PRESETS, SMOKE
from disastervc.common.experiments.ranking import resolved_ranks
from disastervc.common.experiments.report import render_report
from disastervc.common.experiments.results import (
    Evaluation,
    ExperimentResult,
    ExperimentRun,
    ResultsSchemaError,
    ResumeError,
    load_results,
)
from disastervc.common.experiments.stats import bootstrap_interval
from disastervc.services.experiment.cli import main

ROOT = Path(__file__).resolve().parents[1]
MACHINE = {"cpu_count": 2, "platform": "test", "python": "3", "torch": "t", "device": "cpu"}


# ---------------------------------------------------------------- the bootstrap


def test_bootstrap_of_constant_values_is_that_value():
    interval = bootstrap_interval([[0.5] * 10, [0.5] * 7])
    assert interval.mean == interval.low == interval.high == 0.5
    assert (interval.seeds, interval.episodes) == (2, 17)


def test_bootstrap_is_deterministic_and_holds_its_mean():
    rng = np.random.default_rng(3)
    values = [rng.normal(1.0, 0.3, size=n).tolist() for n in (50, 40, 50)]
    first, second = bootstrap_interval(values), bootstrap_interval(values)
    assert first == second
    assert first.low < first.mean < first.high
    assert first.mean == pytest.approx(np.mean([np.mean(v) for v in values]))  # seeds weigh the same


def test_bootstrap_resamples_seeds_not_only_episodes():
    # episodes agree within each seed, seeds disagree: only resampling seeds can show that spread
    per_seed = [[0.0] * 50, [1.0] * 50, [2.0] * 50]
    two_stage = bootstrap_interval(per_seed)
    pooled = bootstrap_interval([sum(per_seed, [])])  # one "seed" of all 150 episodes
    assert 0.0 <= two_stage.low < 1.0 < two_stage.high <= 2.0
    assert two_stage.high - two_stage.low > 4 * (pooled.high - pooled.low)


def test_bootstrap_narrows_with_more_episodes():
    rng = np.random.default_rng(0)
    few = bootstrap_interval([rng.normal(0, 1, 10).tolist()])
    many = bootstrap_interval([rng.normal(0, 1, 400).tolist()])
    assert many.high - many.low < few.high - few.low


@pytest.mark.parametrize("per_seed", [[], [[]], [[1.0], []]])
def test_bootstrap_needs_episodes(per_seed):
    with pytest.raises(ValueError, match="at least one seed"):
        bootstrap_interval(per_seed)


# ---------------------------------------------------------------- made-up experiments


def _evaluation(mode: str, centre: dict[str, float], spread: float, episodes: int, seed: int) -> Evaluation:
    rng = np.random.default_rng(seed)
    values = {metric: (centre.get(metric, 0.5) + spread * rng.uniform(-1, 1, episodes)).tolist()
              for metric in METRIC_NAMES}
    return Evaluation(mode=mode, episodes=values, wall_s=0.0)


def _row(label: str, algo: str, setting: dict[str, float], centre: dict[str, float], seeds: int = 2,
         spread: float = 0.01, greedy: dict[str, float] | None = None, experiment: str = "main") -> list[ExperimentRun]:
    spec = RunSpec(experiment=experiment, label=label, algo=algo, scene="city-earthquake", setting=setting,
                   run_dir=f"runs/{label}", architecture="ego" if algo not in ("sp-ga", "random") else "")
    if not spec.learned:
        return [ExperimentRun(spec=spec, evaluations={"planned": _evaluation("planned", centre, spread, 20, 0)},
                          train=None, curves={})]
    runs = []
    for seed_spec in expand_seeds([spec], seeds):
        seed = int(seed_spec.seed)
        evaluations = {"sampled": _evaluation("sampled", centre, spread, 20, seed),
                       "greedy": _evaluation("greedy", greedy or centre, spread, 20, 100 + seed)}
        curve = [[float(step), 0.1 * seed + step / 1000] for step in (10, 20, 30)]
        runs.append(ExperimentRun(spec=seed_spec, evaluations=evaluations,
                              train={"env_steps": 30, "updates": 2, "episodes": 1, "wall_s": 0.1},
                              curves={"xi": curve, "zeta": curve}))
    return runs


ALGOS = {"DRL-DisasterVC(3D)": "drl-disastervc", "IMPALA": "impala", "IMPACT": "impact", "CA2C": "ca2c",
         "SP": "sp-ga", "Random": "random"}


def _result(experiment: str, runs: list[ExperimentRun], preset=PAPER) -> ExperimentResult:
    return ExperimentResult(experiment=experiment, preset=preset.for_experiment(experiment), command="test",
                            machine=MACHINE, started_utc="now", wall_s=1.0, runs=runs)


def _main(xi: dict[str, float], greedy_xi: dict[str, float] | None = None) -> ExperimentResult:
    setting = {"P": 250, "U": 2, "snr0": 15.0}
    runs = []
    for label, algo in ALGOS.items():
        greedy = {"xi": (greedy_xi or xi)[label]}
        runs += _row(label, algo, setting, {"xi": xi[label]}, greedy=greedy)
    return _result("main", runs)


def _verdicts(result: ExperimentResult) -> dict[tuple[str, str], str]:
    return {(check.claim, check.mode): check.verdict for check in check_claims(result)}


def test_beats_all_baselines_holds_fails_or_is_not_resolved():
    xi = {"DRL-DisasterVC(3D)": 1.5, "IMPALA": 0.4, "IMPACT": 0.6, "CA2C": 0.3, "SP": 1.0, "Random": 0.1}
    greedy = {**xi, "DRL-DisasterVC(3D)": 1.001}  # inside SP's spread: overlapping intervals
    checks = check_claims(_main(xi, greedy))
    by_mode = {check.mode: check for check in checks}
    assert by_mode["sampled"].verdict == HOLDS
    assert by_mode["greedy"].verdict == UNRESOLVED and "intervals overlap: SP" in by_mode["greedy"].why
    losing = check_claims(_main({**xi, "DRL-DisasterVC(3D)": 0.8}))
    assert {check.verdict for check in losing} == {FAILS}
    assert "resolved against: SP" in losing[0].why


def test_ranking_shares_a_rank_where_intervals_overlap():
    xi = {"DRL-DisasterVC(3D)": 1.0, "IMPALA": 1.001, "IMPACT": 0.5, "CA2C": 0.2, "SP": 2.0, "Random": 0.5}
    ranks = {row.label: rank for rank, row in resolved_ranks(_main(xi).rows, "sampled", "xi")}
    assert ranks["SP"] == 1
    assert ranks["DRL-DisasterVC(3D)"] == ranks["IMPALA"] == 2  # not resolved against each other
    assert ranks["IMPACT"] == ranks["Random"] == 4 and ranks["CA2C"] == 6
    energy = {row.label: rank for rank, row in resolved_ranks(
        _result("main", _row("A", "impala", {"U": 2}, {"energy_kj": 10.0}) +
                _row("B", "impact", {"U": 2}, {"energy_kj": 20.0})).rows, "sampled", "energy_kj")}
    assert energy == {"A": 1, "B": 2}  # lower energy ranks first


def _heads_bk(xi_at: dict[tuple[int, int], float]) -> ExperimentResult:
    runs = []
    for (heads, b_k), xi in xi_at.items():
        runs += _row(f"H={heads}, b_K={b_k}", "drl-disastervc", {"P": 250, "U": 2, "snr0": 15.0, "H": heads,
                                                                  "b_K": b_k}, {"xi": xi}, experiment="heads-bk")
    return _result("heads-bk", runs)


def test_heads_and_bk_claims():
    peaked = {(4, 1): 1.0, (4, 2): 1.2, (4, 3): 1.4, (4, 4): 1.1, (1, 3): 1.0, (16, 3): 1.3}
    verdicts = _verdicts(_heads_bk(peaked))
    assert verdicts[("xi rises with b_K up to 3 then drops (read at H = 4)", "sampled")] == HOLDS
    assert verdicts[("H = 4 is best (read at b_K = 3)", "greedy")] == HOLDS
    flat = _verdicts(_heads_bk({**peaked, (4, 4): 1.6, (16, 3): 1.401}))
    assert flat[("xi rises with b_K up to 3 then drops (read at H = 4)", "sampled")] == FAILS
    assert flat[("H = 4 is best (read at b_K = 3)", "sampled")] == UNRESOLVED
    short = check_claims(_heads_bk({(4, 1): 1.0, (4, 3): 1.4}))
    bk = next(check for check in short if check.claim.startswith("xi rises"))
    assert bk.verdict == UNRESOLVED and "not run: a b_K above 3" in bk.why


def test_a_single_outcome_row_does_not_resolve_a_claim_nor_rank_unremarked(tmp_path):
    # one seed, and greedy actions on a fixed scene gave the same result in every episode: a point interval
    peaked = {(4, 1): 1.0, (4, 2): 1.2, (4, 3): 1.4, (4, 4): 1.1, (1, 3): 1.0, (16, 3): 1.3}
    runs = []
    for (heads, b_k), xi in peaked.items():
        setting = {"P": 250, "U": 2, "snr0": 15.0, "H": heads, "b_K": b_k}
        runs += _row(f"H={heads}, b_K={b_k}", "drl-disastervc", setting, {"xi": xi}, seeds=1, experiment="heads-bk")
    for run in runs:
        run.evaluations["greedy"] = Evaluation(mode="greedy", wall_s=0.0, episodes={
            metric: [values[0]] * len(values) for metric, values in run.evaluations["greedy"].episodes.items()})
    result = _result("heads-bk", runs)
    assert single_outcome_rows(result.rows, "greedy") == [f"H={h}, b_K={b}" for h, b in peaked]
    assert single_outcome_rows(result.rows, "sampled") == []
    checks = {(check.claim, check.mode): check for check in check_claims(result)}
    greedy = checks[("H = 4 is best (read at b_K = 3)", "greedy")]
    assert greedy.verdict == UNRESOLVED
    assert greedy.why.startswith("would be 'holds' by the intervals, but H=4, b_K=1; H=4, b_K=2; ")
    assert "resolved for: over H=1, over H=16" in greedy.why
    assert checks[("H = 4 is best (read at b_K = 3)", "sampled")].verdict == HOLDS
    assert checks[("xi rises with b_K up to 3 then drops (read at H = 4)", "sampled")].verdict == HOLDS
    report = render_report(result, [], tmp_path)
    assert report.count("one training seed and the same outcome in every greedy episode, so their intervals") == 1
    assert "every sampled episode, so" not in report


def _sweep(experiment: str, variable: str, values: dict[float, dict[str, dict[str, float]]],
           preset=PAPER) -> ExperimentResult:
    runs = []
    for value, by_label in values.items():
        setting = {"P": 250, "U": 2, "snr0": 15.0, variable: value}
        for label, centre in by_label.items():
            runs += _row(label, ALGOS[label], setting, centre, experiment=experiment)
    return _result(experiment, runs, preset)


def test_quoted_values_are_checked_only_at_the_papers_setting_and_length():
    good = {"DRL-DisasterVC(3D)": {"xi": 2.07, "kappa": 0.84}, "SP": {"xi": 1.0}}
    claim = ("xi(P = 475) = 2.07 and kappa = 0.84", "sampled")
    assert _verdicts(_sweep("pois", "P", {475: good}))[claim] == HOLDS
    far = {**good, "DRL-DisasterVC(3D)": {"xi": 1.2, "kappa": 0.84}}
    assert _verdicts(_sweep("pois", "P", {475: far}))[claim] == FAILS
    assert _verdicts(_sweep("pois", "P", {475: good}, preset=SMOKE))[claim] == UNRESOLVED  # T = 20
    missing = check_claims(_sweep("pois", "P", {175: good}))
    assert any(c.verdict == UNRESOLVED and "not run at P=475" in c.why for c in missing)


def test_orderings_of_the_uv_and_snr_sweeps():
    uvs = _sweep("uvs", "U", {10: {"DRL-DisasterVC(3D)": {"xi": 0.6}, "IMPACT": {"xi": 0.3}},
                              6: {"DRL-DisasterVC(3D)": {"energy_kj": 2000.0}, "SP": {"energy_kj": 5000.0}}})
    verdicts = {claim: verdict for (claim, mode), verdict in _verdicts(uvs).items() if mode == "sampled"}
    assert verdicts["xi(U = 10): DRL-DisasterVC(3D) 0.54 above IMPACT 0.48"] == HOLDS
    assert verdicts["energy at U = 6: DRL-DisasterVC(3D) 2,455.82 kJ below SP 4,740.46 kJ"] == HOLDS
    snr = _sweep("snr", "snr0", {17.0: {"DRL-DisasterVC(3D)": {"zeta": 0.5}, "IMPACT": {"zeta": 0.7},
                                        "IMPALA": {"zeta": 0.2}}})
    zeta = next(c for c in check_claims(snr) if c.claim.startswith("zeta(snr0 = 17)"))
    assert zeta.verdict == FAILS and "resolved against: IMPACT" in zeta.why and "resolved for: IMPALA" in zeta.why


# ---------------------------------------------------------------- plans, presets, budget


def test_seeds_expand_learned_rows_only(tmp_path):
    plan = PLANS["main"](SMOKE, tmp_path)
    runs = expand_seeds(plan, 3, first_seed=5)
    learned = [spec for spec in runs if spec.learned]
    assert len(learned) == 4 * 3 and len(runs) - len(learned) == 2
    assert {spec.seed for spec in learned} == {5, 6, 7}
    assert len({spec.run_dir for spec in learned}) == 12
    assert all(spec.seed is None and not spec.run_dir for spec in runs if not spec.learned)
    assert {spec.architecture for spec in learned} == {"ego"}  # AlgoConfig's default, resolved when planned


def test_cross_design_runs_the_cells_the_claims_read():
    cells = heads_bk_cells(CPU.for_experiment("heads-bk"))
    assert sorted(cells) == sorted({(1, 3), (4, 3), (16, 3), (4, 1), (4, 2), (4, 4)})
    assert len(heads_bk_cells(PAPER)) == 20


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_cpu_preset_fits_two_hours_by_estimate(experiment, tmp_path):
    preset = CPU.for_experiment(experiment)
    plan = PLANS[experiment](preset, tmp_path)
    budget = estimate(plan, preset)
    assert budget.total_s <= TWO_HOURS_S, budget.statement(preset)
    # --jobs 2, as docs/results' experiments ran: the estimate times what such plans took over it
    baselines = any(spec.learned and spec.algo != "drl-disastervc" for spec in plan)
    assert budget.jobs_2_factor == JOBS_2_OVER_ESTIMATE["with baselines" if baselines else "drl-disastervc only"]
    assert budget.jobs_2_s <= ABOUT_TWO_HOURS_S, budget.statement(preset)
    assert preset.budget_note and "h in all" in budget.statement(preset)
    assert f"with --jobs 2 about {budget.jobs_2_s / 3600:.2f} h" in budget.statement(preset)
    assert budget.trainings == preset.seeds * sum(spec.learned for spec in plan)
    assert sum(run_cost_s(spec, preset) for spec in expand_seeds(plan, preset.seeds)) == pytest.approx(budget.total_s)
    if experiment in ("main", "ablation"):
        assert preset.seeds >= 3 and preset.eval_episodes == 50
    assert preset.eval_modes == ("sampled", "greedy")


def test_presets_default_to_fifty_episodes_and_validate_per_experiment():
    assert CPU.eval_episodes == PAPER.eval_episodes == 50 and PAPER.seeds >= 3
    assert CPU.for_experiment("main").per_experiment == ()
    assert set(PRESETS) == {"smoke", "cpu", "paper"} and SMOKE.seeds >= 2
    with pytest.raises(ValueError, match="unknown fields"):
        SMOKE.replace(per_experiment=(("main", (("bogus", 1),)),))
    with pytest.raises(ValueError, match="per_experiment names 'table9'"):
        SMOKE.replace(per_experiment=(("table9", ()),))
    with pytest.raises(ValueError, match="eval_modes"):
        SMOKE.replace(eval_modes=("argmax",))
    with pytest.raises(ValueError, match="heads_bk_design"):
        SMOKE.replace(heads_bk_design="diagonal")


# ---------------------------------------------------------------- results.json


def test_results_round_trip_through_json(tmp_path):
    from disastervc.common.experiments.runner import write_results

    result = _main({"DRL-DisasterVC(3D)": 1.5, "IMPALA": 0.4, "IMPACT": 0.6, "CA2C": 0.3, "SP": 1.0, "Random": 0.1})
    write_results(result, tmp_path)
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["schema"] == 2 and len(data["rows"]) == 6 and data["claims"]
    ours = data["rows"][0]
    assert set(ours["intervals"]) == {"sampled", "greedy"} and ours["seeds"] == [0, 1]
    assert set(ours["intervals"]["sampled"]["xi"]) == {"mean", "low", "high", "seeds", "episodes"}
    assert set(data["rows"][4]["intervals"]) == {"planned"}
    loaded = load_results(tmp_path / "results.json")
    assert [r.spec for r in loaded.runs] == [r.spec for r in result.runs]
    assert loaded.rows[0].interval("greedy", "xi") == result.rows[0].interval("greedy", "xi")
    assert {p.name for p in tmp_path.glob("*.png")} == {"metrics.png", "curves.png"}


@pytest.mark.parametrize("experiment", ["main", "ablation"])
def test_old_results_are_refused_with_what_to_do(experiment, tmp_path):
    # a schema-1 results.json as the first dvc-experiment wrote it: no "schema" key, one seed, means
    old = {"experiment": experiment, "preset": SMOKE.to_dict(), "command": f"dvc-experiment {experiment}",
           "machine": {}, "started_utc": "2026-12-12T15:53:26+00:00", "wall_s": 1.0, "sweep_variable": None,
           "runs": [{"label": "DRL-DisasterVC(3D)", "zeta": {"mean": 0.3, "std": 0.05}}]}
    out = tmp_path / f"{experiment}-cpu"
    out.mkdir()
    (out / "results.json").write_text(json.dumps(old))
    with pytest.raises(ResultsSchemaError, match="schema 1 .* Re-run the experiment"):
        load_results(out / "results.json")
    result = CliRunner().invoke(main, [experiment, "--report-only", "--out", str(out)])
    assert result.exit_code == 2 and "schema 1" in result.output and "Traceback" not in result.output
    assert not (out / "report.md").exists()


def test_a_failing_trajectory_picture_loses_no_results(tmp_path, monkeypatch):
    from disastervc.common.experiments import runner

    monkeypatch.setattr(runner, "execute_run", _fake_execute_run([]))

    def broken(*args, **kwargs):
        raise RuntimeError("no display")

    monkeypatch.setattr(runner, "draw_trajectories", broken)
    lines: list[str] = []
    result = runner.run_experiment("main", SMOKE, tmp_path, log=lines.append)
    assert result.trajectories == [] and any("trajectory pictures not drawn (RuntimeError: no display)" in line
                                             for line in lines)
    assert load_results(tmp_path / "results.json").rows[0].interval("sampled", "xi") == \
        result.rows[0].interval("sampled", "xi")
    assert "## The paper's claims, one by one" in (tmp_path / "report.md").read_text()


def _fake_execute_run(calls: list[RunSpec], stop_after: int | None = None):
    def execute_run(spec, preset, device="cpu", seed=0, show_progress=False):
        if stop_after is not None and len(calls) == stop_after:
            raise KeyboardInterrupt
        calls.append(spec)
        modes = preset.eval_modes if spec.learned else ("planned",)
        return ExperimentRun(spec=spec, evaluations={m: _evaluation(m, {"xi": 0.1}, 0.01, preset.eval_episodes, 0)
                                                 for m in modes},
                         train={"env_steps": 1, "updates": 1, "episodes": 0, "wall_s": 0.0} if spec.learned else None,
                         curves={})
    return execute_run


def test_resume_keeps_the_finished_runs_and_runs_the_others(tmp_path, monkeypatch):
    from disastervc.common.experiments import runner

    first: list[RunSpec] = []
    monkeypatch.setattr(runner, "draw_trajectories", lambda *args, **kwargs: [])
    monkeypatch.setattr(runner, "execute_run", _fake_execute_run(first, stop_after=3))
    with pytest.raises(KeyboardInterrupt):
        runner.run_experiment("main", SMOKE, tmp_path, log=lambda line: None)
    partial = json.loads((tmp_path / "partial-results.json").read_text())
    assert len(partial["runs"]) == 3 and not (tmp_path / "results.json").exists()
    with pytest.raises(ResumeError, match="another eval_seed"):
        runner.run_experiment("main", SMOKE, tmp_path, seed=1, resume=True, log=lambda line: None)
    # the CLI says the same for another preset, cleanly
    refused = CliRunner().invoke(main, ["main", "--preset", "smoke", "--out", str(tmp_path), "--resume",
                                        "--env-steps", "7"])
    assert refused.exit_code == 2 and "another preset" in refused.output and "Traceback" not in refused.output
    second: list[RunSpec] = []
    monkeypatch.setattr(runner, "execute_run", _fake_execute_run(second))
    lines: list[str] = []
    result = runner.run_experiment("main", SMOKE, tmp_path, resume=True, log=lines.append)
    planned = expand_seeds(PLANS["main"](SMOKE, tmp_path), SMOKE.seeds)
    assert [run.spec for run in result.runs] == planned  # in plan order, the kept runs among them
    assert second == planned[3:] and "resuming: 3 of 10 runs are in" in lines[0]
    assert "- Resumed: 3 of the 10 runs were made by an earlier" in (tmp_path / "report.md").read_text()
    assert not (tmp_path / "partial-results.json").exists() and (tmp_path / "results.json").is_file()
