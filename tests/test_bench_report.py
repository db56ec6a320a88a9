"""bench/run_all.py's table: each figure beside its same-run reference, with the verdict it earns."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import run_all  # noqa: E402  (bench/ is scripts, not a package)
from xi_race import race_summary  # noqa: E402


def race(ours_steps=(500.0, 520.0, 480.0, 500.0), rllib_steps=(200.0, 210.0, 190.0, 200.0),
         ours_xi=(80.0, 90.0, 70.0, 85.0, 95.0), rllib_xi=(None,) * 5):
    """The race as load_race gives it: rounds of steady throughput, and each side's seeds summarised."""
    pairs = enumerate(zip(ours_steps, rllib_steps, strict=True), 1)
    rounds = [{"round": n, "order": "ours first" if n % 2 else "APPO first", "ours": o, "ours_trained": 900.0,
               "theirs": t, "theirs_trained": 400.0} for n, (o, t) in pairs]
    return {"rounds": rounds, "xi": {"ours": race_summary(list(ours_xi), 300.0),
                                     "theirs": race_summary(list(rllib_xi), 300.0)}}


def results(**race_args):
    return {"machine": {"cpus": 2, "platform": "test"}, "finished_utc": "now", "parts": {"bench_rllib.py": 0},
            "race": race(**race_args)}


def row(rows, text):
    (found,) = [r for r in rows if text in r["figure"]]
    return found


def test_the_race_runs_a_b_b_a_and_the_time_to_xi_seeds_alternate():
    assert run_all.race_order(4) == [(1, "ours"), (1, "rllib"), (2, "rllib"), (2, "ours"),
                                     (3, "ours"), (3, "rllib"), (4, "rllib"), (4, "ours")]
    plan = run_all.steps(quick=False)
    xi_outputs = [Path(args[args.index("--output") + 1]).name for _, args, _ in plan if "--xi-only" in args]
    assert xi_outputs[:4] == ["results_xi_ours_s0.json", "results_xi_rllib_s0.json", "results_xi_rllib_s1.json",
                              "results_xi_ours_s1.json"]
    assert len(xi_outputs) == 2 * run_all.XI_SEEDS
    keys = [run_all.part_key(script, args) for script, args, _ in plan]
    assert len(keys) == len(set(keys))  # every step's exit code is kept under a name of its own


def test_throughput_is_the_mean_of_the_rounds_ratios_and_every_round_must_pass():
    rows = run_all.summary_rows(results())
    steps = row(rows, "learned from (steady")
    ratios = [o / t for o, t in zip((500, 520, 480, 500), (200, 210, 190, 200), strict=True)]
    assert steps["ratio"] == pytest.approx(sum(ratios) / 4)
    assert steps["verdict"] == "ok" and "mean of 4 A-B-B-A rounds" in steps["figure"]
    assert [r["figure"].split(":")[0] for r in rows if r["figure"].startswith("round ")] == [
        "round 1 (ours first)", "round 2 (APPO first)", "round 3 (ours first)", "round 4 (APPO first)"]
    # a mean past 2x with one round under 1.5x is a miss
    assert row(run_all.summary_rows(results(ours_steps=(700.0, 700.0, 700.0, 280.0))),
               "learned from (steady")["verdict"] == "MISS"
    # fewer than 3 rounds cannot pass, and a round missing one side fails the row, saying so
    assert row(run_all.summary_rows(results(ours_steps=(500.0, 500.0), rllib_steps=(200.0, 200.0))),
               "learned from (steady")["verdict"] == "MISS"
    missing = row(run_all.summary_rows(results(rllib_steps=(200.0, None, 200.0, 200.0))), "learned from (steady")
    assert missing["verdict"] == "MISS" and missing["reference_text"] == "missing in a round"


def test_time_to_xi_compares_medians_over_seeds_and_a_missing_side_fails():
    xi = row(run_all.summary_rows(results()), "time to xi")
    assert xi["ours"] == 85.0 and xi["verdict"] == "ok"  # APPO reached it in none of its 5 seeds
    assert xi["ours_text"] == "85 (70-95, 5/5 reached)" and xi["reference_text"] == "not reached in 300 (0/5 reached)"
    slower = row(run_all.summary_rows(results(rllib_xi=(60.0, 50.0, 70.0, None, 65.0))), "time to xi")
    assert slower["reference"] == 65.0 and slower["verdict"] == "MISS"
    # two of five seeds reaching it is no median
    assert run_all.race_summary([10.0, 20.0, None, None, None], 300.0)["median_s"] is None
    assert row(run_all.summary_rows(results(ours_xi=(10.0, 20.0, None, None, None))), "time to xi")["verdict"] == "MISS"
    # a side with fewer seeds than the race asks (a part that did not run) fails the row
    short = row(run_all.summary_rows(results(rllib_xi=(100.0, 100.0))), "time to xi")
    assert short["verdict"] == "MISS"
    assert row(run_all.summary_rows(results(rllib_xi=())), "time to xi")["reference_text"] == "missing"


def test_the_race_is_read_from_its_part_files(tmp_path, monkeypatch):
    import json
    monkeypatch.setattr(run_all, "HERE", tmp_path)
    # both sides by one definition: steady sampled x share of batches used, and x gets per batch put
    (tmp_path / "results_race_ours_r1.json").write_text(json.dumps(
        {"runs": [{"sampled_env_steps_per_s": 500.0, "trained_env_steps_per_s": 1400.0,
                   "buffer": {"batches_put": 100, "batches_used": 100, "gets": 300}}]}))
    (tmp_path / "results_race_rllib_r1.json").write_text(json.dumps(
        {"throughput": {"sampled_env_steps_per_s": 400.0, "trained_env_steps_per_s": 430.0,
                        "buffer": {"batches_put": 200, "batches_used": 150, "gets": 200}}}))
    (tmp_path / "results_xi_ours_s0.json").write_text(json.dumps(
        {"runs": [], "time_to_xi": {"seconds_to_xi": 42.0, "seconds_cap": 60.0}}))
    loaded = run_all.load_race(quick=True)
    assert loaded["rounds"] == [{"round": 1, "order": "ours first", "ours": 500.0, "ours_trained": 1500.0,
                                 "theirs": 300.0, "theirs_trained": 400.0}]  # a quarter of APPO's batches unused
    assert loaded["xi"]["ours"]["median_s"] == 42.0 and loaded["xi"]["theirs"]["seeds"] == 0
    # a side without the counts (an RLlib whose buffer could not be instrumented) is a missing figure
    (tmp_path / "results_race_rllib_r1.json").write_text(json.dumps(
        {"throughput": {"sampled_env_steps_per_s": 400.0, "trained_env_steps_per_s": 430.0, "buffer": None}}))
    assert run_all.load_race(quick=True)["rounds"][0]["theirs"] is None


def test_a_part_that_did_not_run_is_named():
    data = results()
    data["parts"] = {"bench_rllib.py": -1, "bench_sim.py": 0}
    table = run_all.markdown(data, run_all.summary_rows(data))
    assert "bench_rllib.py (-1)" in table and "bench_sim.py (0)" not in table


def test_the_step_cost_splits_into_a_fixed_part_per_call_and_a_part_per_env():
    # seconds per batched step = 250 us + 16 us per env
    rates = {str(n): n / (250e-6 + 16e-6 * n) for n in (8, 32, 64)}
    fixed_us, per_env_us = run_all.step_cost_fit(rates)
    assert abs(fixed_us - 250.0) < 1e-6 and abs(per_env_us - 16.0) < 1e-6
    assert run_all.step_cost_fit({"8": 1000.0}) is None
    sim = {"single_env_steps_per_s": 4000.0, "obs_copy_per_s": {"1": 2e5, "64": 4e4},
           "batched_env_steps_per_s": {**rates}, "targets": {"single_env_steps_per_s": 1e4,
                                                            "batched_env_steps_per_s": 3e4}}
    sim["obs_copy_per_s"].update({n: 4e4 for n in rates})
    fixed = row(run_all.summary_rows({"sim": sim}), "fixed per call")
    assert abs(fixed["ours"] - 250.0) < 1e-6 and fixed["reference"] == 250.0  # 1 / 4000 steps/s


def test_report_only_rebuilds_the_table_from_the_part_files(tmp_path, monkeypatch):
    import json
    monkeypatch.setattr(run_all, "HERE", tmp_path)
    assert run_all.report_only() == 1  # nothing measured yet
    run = results()
    previous = {"finished_utc": "then", "quick": True, "machine": run["machine"], "parts": run["parts"],
                "wall_s": 1.0}
    (tmp_path / "results.json").write_text(json.dumps(previous))
    counts = {"batches_put": 10, "batches_used": 10, "gets": 30}
    (tmp_path / "results_race_ours_r1.json").write_text(json.dumps(
        {"runs": [{"sampled_env_steps_per_s": 800.0, "trained_env_steps_per_s": 900.0, "buffer": counts}]}))
    (tmp_path / "results_race_rllib_r1.json").write_text(json.dumps(
        {"throughput": {"sampled_env_steps_per_s": 400.0, "trained_env_steps_per_s": 300.0, "buffer": counts}}))
    assert run_all.report_only() == 0
    table = (tmp_path / "RESULTS.md").read_text()
    assert "(then)" in table and "| 800 | 400 | RLlib APPO, the same round |" in table
    assert json.loads((tmp_path / "results.json").read_text())["summary"]


def test_the_learner_in_the_cluster_is_judged_and_its_overhead_read_in_wall_seconds():
    # a part recorded before the definition changed: (CPU - update) / CPU, 0 where the target pass overlapped
    learner = {"cpu_s": 135.0, "update_s": 140.0, "wait_s": 4.0, "overhead_share": 0.0}
    cluster = {"runs": [{"actors": 2, "wall_s": 164.0, "sampled_env_steps_per_s": 96.0, "rss_total_bytes": 2**30,
                         "trained_env_steps_per_s": 1020.0, "processes": {"learner": learner}}]}
    rows = run_all.summary_rows({"machine": {"cpus": 2}, "parts": {}, "cluster": cluster})
    overhead = row(rows, "learner framework overhead")
    assert overhead["ours"] == pytest.approx(1 - 140.0 / 160.0)  # 1 - update / (wall - waiting)
    assert overhead["verdict"] == "MISS"  # 12.5% against < 10%
    assert row(rows, "learner transitions/s in the cluster")["verdict"] == "ok"  # the in-cluster target
