"""bench/run_all.py's simulator rows from a bench_sim part with the two-core run and the compiled floor."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import run_all  # noqa: E402  (bench/ is scripts, not a package)


def sim_part(single: float, two_cores: float) -> dict:
    return {"single_env_steps_per_s": single, "obs_copy_per_s": {"1": 2e5, "10": 7e4, "64": 6e4},
            "batched_env_steps_per_s": {"10": 2e5, "64": 3.6e5}, "two_core_batch": 64,
            "two_core_env_steps_per_s": two_cores, "two_core_env_steps_per_s_cpu": 4.7e5,
            "floor_env_steps_per_s": 5.8e5, "targets": {"single_env_steps_per_s": 1e4, "batched_env_steps_per_s": 1e5}}


def by_figure(rows: list) -> dict:
    return {row["figure"]: row for row in rows}


def test_the_targets_are_judged_on_one_env_and_on_two_cores_against_the_floor() -> None:
    rows = by_figure(run_all.summary_rows({"sim": sim_part(single=35_000.0, two_cores=250_000.0)}))
    one = rows["one env, steps/s (one core)"]
    assert one["verdict"] == "ok" and one["reference"] == 5.8e5 and "floor" in one["reference_name"]
    two = rows["batched, 2 processes x N=64, env steps/s on 2 cores"]
    assert two["verdict"] == "ok" and two["reference"] == 2 * 5.8e5
    assert rows["batched N=64, env steps/s (one core)"]["verdict"] == "n/a"
    per_env = rows["cost of a step per env, us (same fit)"]
    assert abs(per_env["reference"] - 1e6 / 5.8e5) < 1e-9
    missed = by_figure(run_all.summary_rows({"sim": sim_part(single=9_000.0, two_cores=90_000.0)}))
    assert missed["one env, steps/s (one core)"]["verdict"] == "MISS"
    assert missed["batched, 2 processes x N=64, env steps/s on 2 cores"]["verdict"] == "MISS"
