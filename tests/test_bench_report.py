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


def test_a_part_that_did_not_run_is_named():
    data = results(1.0, 2.0)
    data["parts"] = {"bench_rllib.py": -1, "bench_sim.py": 0}
    table = run_all.markdown(data, run_all.summary_rows(data))
    assert "bench_rllib.py (-1)" in table and "bench_sim.py (0)" not in table
