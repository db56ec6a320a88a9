"""bench/run_all.py's table: each figure beside its same-run reference, with the verdict it earns."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import run_all  # noqa: E402  (bench/ is scripts, not a package)


def results(ours_xi_s, rllib_xi_s, ours_steps=500.0, rllib_steps=200.0):
    return {
        "machine": {"cpus": 2, "platform": "test"}, "finished_utc": "now", "parts": {"bench_rllib.py": 0},
        "cluster_impact": {"runs": [{"sampled_env_steps_per_s": ours_steps, "trained_env_steps_per_s": 900.0}],
                           "time_to_xi": {"seconds_to_xi": ours_xi_s, "seconds_cap": 300.0}},
        "rllib": {"throughput": {"sampled_env_steps_per_s": rllib_steps, "trained_env_steps_per_s": 400.0},
                  "time_to_xi": {"seconds_to_xi": rllib_xi_s, "seconds_cap": 300.0}},
    }


def row(rows, text):
    (found,) = [r for r in rows if text in r["figure"]]
    return found


def test_end_to_end_rows_compare_with_rllib_and_say_when_xi_was_not_reached():
    rows = run_all.summary_rows(results(ours_xi_s=80.0, rllib_xi_s=None))
    steps = row(rows, "env steps/s learned from")
    assert steps["ratio"] == 2.5 and steps["verdict"] == "ok"
    xi = row(rows, "time to xi")
    assert xi["verdict"] == "ok" and xi["reference_text"] == "not reached in 300"
    table = run_all.markdown(results(80.0, None), rows)
    assert "| 80.00 | not reached in 300 |" in table


def test_slower_or_unreached_is_a_miss_and_neither_reached_is_not_a_verdict():
    assert row(run_all.summary_rows(results(120.0, 60.0)), "time to xi")["verdict"] == "MISS"
    assert row(run_all.summary_rows(results(None, 60.0)), "time to xi")["verdict"] == "MISS"
    assert row(run_all.summary_rows(results(None, None)), "time to xi")["verdict"] == "n/a"
    assert row(run_all.summary_rows(results(1.0, 2.0, ours_steps=300.0)), "learned from")["verdict"] == "MISS"


def test_two_rounds_are_averaged_and_each_is_shown():
    data = results(80.0, 90.0, ours_steps=800.0, rllib_steps=400.0)
    data["cluster_impact_2"] = {"runs": [{"sampled_env_steps_per_s": 700.0, "trained_env_steps_per_s": 2000.0}]}
    data["rllib_2"] = {"throughput": {"sampled_env_steps_per_s": 380.0, "trained_env_steps_per_s": 390.0}}
    rows = run_all.summary_rows(data)
    steps = row(rows, "learned from (steady")
    assert steps["ours"] == 750.0 and steps["reference"] == 390.0 and steps["verdict"] == "MISS"  # 1.92x
    assert "mean of 2 rounds" in steps["figure"]
    assert [r["ratio"] for r in rows if r["figure"].startswith("round ")] == [2.0, 700.0 / 380.0]
    assert row(rows, "transitions/s (every")["ours"] == 1450.0
    del data["rllib_2"]  # APPO's second round missing: no mean over unequal halves
    assert row(run_all.summary_rows(data), "learned from (steady")["reference"] is None


def test_a_part_that_did_not_run_is_named():
    data = results(1.0, 2.0)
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
    run = results(80.0, 90.0)
    previous = {"finished_utc": "then", "quick": False, "machine": run["machine"], "parts": run["parts"],
                "wall_s": 1.0}
    (tmp_path / "results.json").write_text(json.dumps(previous))
    (tmp_path / "results_cluster_impact.json").write_text(json.dumps(run["cluster_impact"]))
    (tmp_path / "results_rllib.json").write_text(json.dumps(run["rllib"]))
    assert run_all.report_only() == 0
    table = (tmp_path / "RESULTS.md").read_text()
    assert "(then)" in table and "| 80.00 | 90.00 | RLlib APPO |" in table
    assert json.loads((tmp_path / "results.json").read_text())["summary"]
