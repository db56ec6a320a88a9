"""`make bench`: every benchmark in turn, each in its own process (so one's threads and imports do not
skew the next), then bench/results.json and bench/RESULTS.md: each figure beside its reference
measured in the same run, and its target.

RLlib runs in its own environment (bench/.venv-rllib, made by ``make bench-rllib-env``); without it
the RLlib rows say so and the rest still runs. ``--quick`` shortens everything to a smoke check whose
numbers mean nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).parent
RLLIB_PYTHON = HERE / ".venv-rllib" / "bin" / "python"
XI_TARGET = 0.003
"""Fixed xi of the time-to-xi race on the tiny scene: about 2.3x the uniform random policy's 0.0013."""


def steps(quick: bool) -> list[tuple[str, list[str], Path]]:
    """(script, arguments, interpreter) of each benchmark, in order."""
    py = Path(sys.executable)
    xi_seconds = "60" if quick else "300"
    return [
        ("bench_sim.py", ["--quick"] if quick else [], py),
        ("bench_transport.py", ["--quick"] if quick else [], py),
        ("bench_learner.py", ["--seconds", "1" if quick else "5", "--profile"], py),
        # scaling: the full model (our main job) with 1, 2 and 4 actors
        ("bench_cluster.py", ["--actors", "1", "2", "4", "--env-steps", "1500" if quick else "15000",
                              "--output", str(HERE / "results_cluster.json")], py),
        # the same algorithm as APPO (IMPACT: no MHRA, no PC), 2 actors, and the race to a fixed xi
        ("bench_cluster.py", ["--actors", "2", "--algo", "impact", "--env-steps", "3000" if quick else "80000",
                              "--xi-target", str(XI_TARGET), "--xi-seconds", xi_seconds,
                              "--output", str(HERE / "results_cluster_impact.json")], py),
        ("profile_cluster.py", ["--seconds", "5" if quick else "20", "--warmup", "10" if quick else "20"], py),
        ("bench_rllib.py", ["--seconds", "20" if quick else "120", "--xi-target", str(XI_TARGET),
                            "--xi-seconds", xi_seconds], RLLIB_PYTHON),
        # a second round of both throughput runs, in the same order: this VM's speed drifts over minutes,
        # and ours then APPO then ours then APPO puts each system in both halves of the comparison
        ("bench_cluster.py", ["--actors", "2", "--algo", "impact", "--env-steps", "3000" if quick else "80000",
                              "--output", str(HERE / "results_cluster_impact_2.json")], py),
        ("bench_rllib.py", ["--seconds", "20" if quick else "120",
                            "--output", str(HERE / "results_rllib_2.json")], RLLIB_PYTHON),
    ]


def load(name: str) -> dict[str, Any] | None:
    path = HERE / name
    return json.loads(path.read_text()) if path.exists() else None


def _row(section: str, figure: str, ours: float | None, reference: float | None, reference_name: str,
         target: str, ok: bool | None, unit: str = "") -> dict[str, Any]:
    ratio = ours / reference if ours is not None and reference else None
    return {"section": section, "figure": figure, "ours": ours, "reference": reference,
            "reference_name": reference_name, "ratio": ratio, "target": target,
            "verdict": "n/a" if ok is None else ("ok" if ok else "MISS"), "unit": unit}


def summary_rows(results: dict[str, Any]) -> list[dict[str, Any]]:
    """The table: one row per figure, each with the reference it is compared with."""
    rows: list[dict[str, Any]] = []
    sim = results.get("sim")
    if sim:
        rows += simulator_rows(sim)
    transport = results.get("transport")
    if transport:
        for entry in transport["throughput"]:
            rows.append(_row("2 transport", f"trajectory batches ({entry['message']}, {entry['message_mb']:.1f} MB), "
                             "MB/s", entry["protocol_mb_per_s"], entry["bare_mb_per_s"],
                             "bare pyzmq PUSH/PULL, same bytes", ">= 0.8 x bare",
                             entry["ratio"] >= transport["target_ratio"]))
            rows.append(_row("2 transport", f"trajectory batches ({entry['message']}), batches/s",
                             entry["protocol_messages_per_s"], entry["bare_messages_per_s"], "bare pyzmq", "-", None))
        lat = transport["weight_broadcast"]
        rows.append(_row("2 transport", f"weight broadcast ({lat['message_mb']:.1f} MB) to every actor, p50 ms",
                         lat["p50_ms"], None, "-", "-", None))
        rows.append(_row("2 transport", "weight broadcast, p99 ms", lat["p99_ms"], None, "-", "-", None))
        for entry in transport.get("curve", []):
            rows.append(_row("2 transport", f"CURVE on: trajectory batches ({entry['message']}, "
                             f"{entry['message_mb']:.1f} MB), MB/s", entry["curve_mb_per_s"],
                             entry["protocol_mb_per_s"], "the same protocol path in plaintext", "-", None))
    learner = results.get("learner")
    if learner:
        for model in learner["models"]:
            rate = model["learner_transitions_per_s"]["median"]
            full = model["model"].startswith("full")
            rows.append(_row("3 learner", f"{model['model']}: transitions/s", rate, None, "-",
                             ">= 1,000" if full else "-", rate >= 1000 if full else None))
            rows.append(_row("3 learner", f"{model['model']}: FLOP/s", model["achieved_flop_per_s"],
                             learner["matmul_flop_per_s"], "float32 matmul, same threads", "-", None))
            act = model["actor_obs_per_s"]["median"]
            rows.append(_row("3 learner", f"{model['model']}: actor inference, obs/s (batches of 16)", act, None, "-",
                             ">= 1,000" if full else "-", act >= 1000 if full else None))
    impact, rllib = results.get("cluster_impact"), results.get("rllib")
    if impact:
        rounds = end_to_end_rounds(results)
        ours, theirs = _mean_of(rounds, "ours"), _mean_of(rounds, "theirs")
        rows.append(_row("4 end to end", "IMPACT, 2 actors, city-earthquake: env steps/s learned from (steady"
                         + (f", mean of {len(rounds)} rounds)" if len(rounds) > 1 else ")"),
                         ours, theirs, "RLlib APPO, same env, network and batches", ">= 2 x RLlib",
                         ours >= 2 * theirs if theirs else None))
        if len(rounds) > 1:
            for number, one in enumerate(rounds, 1):
                rows.append(_row("4 end to end", f"round {number}: IMPACT env steps/s learned from", one["ours"],
                                 one["theirs"], "RLlib APPO, run right after", "-", None))
        ours_t = _mean_of(rounds, "ours_trained")
        theirs_t = _mean_of(rounds, "theirs_trained")
        rows.append(_row("4 end to end", "IMPACT: learner transitions/s (every replayed use)", ours_t, theirs_t,
                         "RLlib APPO", "-", None))
        ours_xi, ours_cap = _time_to_xi(impact)
        theirs_xi, theirs_cap = _time_to_xi(rllib)
        ok = _no_slower(ours_xi, theirs_xi) if ours_cap is not None and theirs_cap is not None else None
        row = _row("4 end to end", f"time to xi >= {XI_TARGET} on tiny, s (lower is better)", ours_xi, theirs_xi,
                   "RLlib APPO", "<= RLlib", ok)
        for side, value, cap in (("ours", ours_xi, ours_cap), ("reference", theirs_xi, theirs_cap)):
            if value is None and cap is not None:
                row[f"{side}_text"] = f"not reached in {cap:.0f}"
        rows.append(row)
    cluster = results.get("cluster")
    if cluster:
        for run in cluster["runs"]:
            rows.append(_row("5 scaling", f"full model, {run['actors']} actor(s): env steps/s learned from (steady)",
                             run["sampled_env_steps_per_s"], None, "-", "-", None))
            rows.append(_row("5 scaling", f"full model, {run['actors']} actor(s): RSS of all processes, MB",
                             run["rss_total_bytes"] / 2**20, None, "-", "-", None))
            for name, figures in run["processes"].items():
                if "overhead_share" in figures:
                    rows.append(_row("5 scaling", f"{run['actors']} actor(s): {name} framework overhead",
                                     figures["overhead_share"], None, "-", "< 10%",
                                     figures["overhead_share"] < 0.10, unit="share"))
    return rows


def simulator_rows(sim: dict[str, Any]) -> list[dict[str, Any]]:
    """bench_sim's rows. The reference is the compiled floor (only the per-env arithmetic of a step, one
    core; twice it for two cores) where the part measured it, else the older copy of the observation."""
    rows: list[dict[str, Any]] = []
    single, floor = sim["single_env_steps_per_s"], sim.get("floor_env_steps_per_s")
    floor_name = "compiled per-env arithmetic of a step (floor), one core"
    reference, reference_name = (floor, floor_name) if floor else (sim["obs_copy_per_s"]["1"],
                                                                   "writing one observation array")
    rows.append(_row("1 simulator", "one env, steps/s (one core)", single, reference, reference_name,
                     ">= 10,000", single >= sim["targets"]["single_env_steps_per_s"]))
    best_n = max(sim["batched_env_steps_per_s"], key=lambda n: sim["batched_env_steps_per_s"][n])
    batched = sim["batched_env_steps_per_s"][best_n]
    two_cores = sim.get("two_core_env_steps_per_s")
    if two_cores is None:  # a part from before the two-core run: the one-core batch against its old target
        rows.append(_row("1 simulator", f"batched N={best_n}, env steps/s", batched, sim["obs_copy_per_s"][best_n],
                         f"writing {best_n} observation arrays (per array)", ">= 30,000",
                         batched >= sim["targets"]["batched_env_steps_per_s"]))
    else:
        rows.append(_row("1 simulator", f"batched N={best_n}, env steps/s (one core)", batched, floor, floor_name,
                         "-", None))
        rows.append(_row("1 simulator", f"batched, 2 processes x N={sim['two_core_batch']}, env steps/s on 2 cores",
                         two_cores, 2 * floor,
                         "the floor on two cores (2 x one core)", ">= 100,000",
                         two_cores >= sim["targets"]["batched_env_steps_per_s"]))
        rows.append(_row("1 simulator", "the same, env steps per CPU second of each process, summed",
                         sim["two_core_env_steps_per_s_cpu"], 2 * floor, "the floor on two cores (2 x one core)", "-",
                         None))
    fit = step_cost_fit(sim["batched_env_steps_per_s"])
    if fit is not None:
        fixed_us, per_env_us = fit
        sizes = ", ".join(sim["batched_env_steps_per_s"])
        rows.append(_row("1 simulator", f"cost of a step fixed per call, us (fit over batched N = {sizes})",
                         fixed_us, 1e6 / single, "one env's whole step, us", "-", None))
        rows.append(_row("1 simulator", "cost of a step per env, us (same fit)", per_env_us,
                         1e6 / floor if floor else None, "the floor's env step, us" if floor else "-", "-", None))
    return rows


def end_to_end_rounds(results: dict[str, Any]) -> list[dict[str, float | None]]:
    """Each round's steady throughput of ours (IMPACT, 2 actors) and of RLlib APPO run after it: round 1
    from the parts ``cluster_impact`` and ``rllib``, round 2 from ``cluster_impact_2`` and ``rllib_2``
    where that round ran."""
    rounds = []
    for suffix in ("", "_2"):
        impact, rllib = results.get(f"cluster_impact{suffix}"), results.get(f"rllib{suffix}")
        if not impact:
            continue
        run, throughput = impact["runs"][0], (rllib or {}).get("throughput")
        rounds.append({"ours": run["sampled_env_steps_per_s"], "ours_trained": run["trained_env_steps_per_s"],
                       "theirs": throughput["sampled_env_steps_per_s"] if throughput else None,
                       "theirs_trained": throughput["trained_env_steps_per_s"] if throughput else None})
    return rounds


def _mean_of(rounds: list[dict[str, float | None]], key: str) -> float | None:
    """Mean of ``key`` over the rounds; None unless every round has it (a mean over different rounds
    for the two systems would compare different halves of the run)."""
    values = [one[key] for one in rounds]
    if not values or any(value is None for value in values):
        return None
    return float(np.mean(values))


def step_cost_fit(batched_rates: dict[str, float]) -> tuple[float, float] | None:
    """Least-squares line through the seconds one batched step takes against its N envs: (fixed
    microseconds per call, microseconds per env). The fixed part is what a step costs whatever the
    number of envs (Python and NumPy calls on small arrays); where it is close to one env's whole step,
    that call overhead, not the arithmetic, bounds the single env. None with fewer than 2 sizes."""
    if len(batched_rates) < 2:
        return None
    sizes = np.array([float(n) for n in batched_rates])
    seconds = sizes / np.array(list(batched_rates.values()), dtype=float)
    per_env, fixed = np.polyfit(sizes, seconds, 1)
    return float(fixed * 1e6), float(per_env * 1e6)


def _time_to_xi(results: dict[str, Any] | None) -> tuple[float | None, float | None]:
    """(seconds to the xi target or None if not reached, the time cap or None if not run)."""
    entry = (results or {}).get("time_to_xi")
    if not entry:
        return None, None
    return entry["seconds_to_xi"], entry["seconds_cap"]


def _no_slower(ours: float | None, theirs: float | None) -> bool | None:
    """Ours reached the xi no later than theirs (None: neither reached it, nothing to compare)."""
    if ours is None or theirs is None:
        return None if ours is None and theirs is None else ours is not None
    return ours <= theirs


def write_sim_profiles(sim: dict[str, Any] | None) -> None:
    """bench_sim's cProfile tops (own time per function) as text under bench/profiles/."""
    if not sim:
        return
    folder = HERE / "profiles"
    folder.mkdir(exist_ok=True)
    for key, title in (("profile_single", "one DisasterSimEnv"), ("profile_batched", "BatchedDisasterSim")):
        lines = [f"# {title}, scene {sim['scene']['name']}: cProfile, functions by own time", "",
                 f"{'own':>6} {'own s':>8} {'cum s':>8} {'calls':>8}  function"]
        for row in sim.get(key, []):
            lines.append(f"{row['own_share']:>6.1%} {row['own_s']:>8.4f} {row['cumulative_s']:>8.4f} "
                         f"{row['calls']:>8}  {row['function']}")
        (folder / f"sim_{key.removeprefix('profile_')}.txt").write_text("\n".join(lines) + "\n")


def _fmt(value: float | None, unit: str) -> str:
    if value is None:
        return "-"
    if unit == "share":
        return f"{value:.1%}"
    if abs(value) >= 1e9:
        return f"{value / 1e9:,.1f} G"
    return f"{value:,.0f}" if abs(value) >= 100 else f"{value:,.2f}"


def markdown(results: dict[str, Any], rows: list[dict[str, Any]]) -> str:
    machine = results["machine"]
    lines = [f"# `make bench` on {machine['cpus']} cores, {machine['platform']} ({results['finished_utc']})", "",
             "Every reference was measured in the same run, on the same machine. Generated by `bench/run_all.py`;",
             "the figures behind each row are in `bench/results.json`.", "",
             "| section | figure | ours | reference | reference is | ours / ref | target | verdict |",
             "|---|---|---:|---:|---|---:|---|---|"]
    for row in rows:
        ratio = "-" if row["ratio"] is None else f"{row['ratio']:.2f}"
        ours = row.get("ours_text") or _fmt(row["ours"], row["unit"])
        reference = row.get("reference_text") or _fmt(row["reference"], row["unit"])
        lines.append(f"| {row['section']} | {row['figure']} | {ours} | {reference} | {row['reference_name']} | "
                     f"{ratio} | {row['target']} | {row['verdict']} |")
    missing = [name for name, value in results["parts"].items() if value != 0]
    if missing:
        codes = ", ".join(f"{name} ({results['parts'][name]})" for name in missing)
        lines += ["", f"Not measured this run (exit code; -1: its environment is missing): {codes}"]
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a smoke run of every benchmark (meaningless numbers)")
    parser.add_argument("--report-only", action="store_true",
                        help="measure nothing: rebuild results.json and RESULTS.md from the last run's part files")
    args = parser.parse_args()
    if args.report_only:
        return report_only()
    parts: dict[str, int] = {}
    started = time.perf_counter()
    for stale in HERE.glob("results_*.json"):  # a part that fails must not report an older run's figures
        stale.unlink()
    plan = steps(args.quick)
    for index, (script, script_args, python) in enumerate(plan, 1):
        label = f"{script} {' '.join(script_args)}".strip()
        print(f"\n=== [{index}/{len(plan)}] {label} ({time.perf_counter() - started:.0f} s so far) ===", flush=True)
        if not python.exists():
            print(f"skipped: {python} does not exist (make bench-rllib-env)", flush=True)
            parts[script] = -1
            continue
        t0 = time.perf_counter()
        code = subprocess.call([str(python), str(HERE / script), *script_args])
        print(f"--- {script}: exit {code}, {time.perf_counter() - t0:.0f} s", flush=True)
        key = script if script not in parts else f"{script} {script_args[-1]}"
        parts[key] = code
    results: dict[str, Any] = {
        "finished_utc": datetime.now(UTC).isoformat(timespec="seconds"), "quick": args.quick,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
                    "load_average_1min_at_end": os.getloadavg()[0]},
        "parts": parts, "wall_s": round(time.perf_counter() - started, 1),
        **{key: load(name) for key, name in PARTS.items()},
    }
    write_sim_profiles(results["sim"])
    write_report(results)
    return 0 if all(code == 0 for code in parts.values()) else 1


PARTS = {"sim": "results_sim.json", "transport": "results_transport.json", "learner": "results_learner.json",
         "cluster": "results_cluster.json", "cluster_impact": "results_cluster_impact.json",
         "rllib": "results_rllib.json", "cluster_impact_2": "results_cluster_impact_2.json",
         "rllib_2": "results_rllib_2.json"}


def write_report(results: dict[str, Any]) -> None:
    rows = summary_rows(results)
    results["summary"] = rows
    (HERE / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    table = markdown(results, rows)
    (HERE / "RESULTS.md").write_text(table)
    print("\n" + table)
    print(f"wrote {HERE / 'results.json'} and {HERE / 'RESULTS.md'}")


def report_only() -> int:
    """The table again from the part files of the last full run (e.g. after a change to the table);
    the run's date, exit codes and wall time come from its results.json."""
    previous = load("results.json")
    if previous is None:
        print(f"no {HERE / 'results.json'}: run the benchmarks first (make bench)", file=sys.stderr)
        return 1
    results = {key: previous[key] for key in ("finished_utc", "quick", "machine", "parts", "wall_s")}
    results.update({key: load(name) for key, name in PARTS.items()})
    write_report(results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
