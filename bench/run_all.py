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
from bench_cluster import learner_overhead  # bench/, beside this script
from xi_race import race_summary

HERE = Path(__file__).parent
RLLIB_PYTHON = HERE / ".venv-rllib" / "bin" / "python"
XI_TARGET = 0.2
"""Fixed xi of the time-to-xi race on the tiny scene, under the second reading of the serviced set: about
2.5x the uniform random policy's 0.079 (50 episodes; its mean over 10 episodes has a spread of about
0.02) and a quarter of SP (GA)'s 0.819. (The first reading's 0.003 is reached by the untrained policy's
first episodes.) IMPACT through our cluster reached it in 103 s in one calibration run on busy cores
(130 s without return and advantage normalisation, as the race runs it)."""


RACE_PAIRS = 4
"""Throughput rounds of the race, each a pair (ours, RLlib's), in A-B-B-A order: A-B, B-A, A-B, B-A, so
linear drift in the machine's speed falls on both systems alike."""
XI_SEEDS = 5
"""Training seeds of the time-to-xi race per side, alternating which side goes first."""


def race_order(pairs: int) -> list[tuple[int, str]]:
    """(round, side) in the order they run: A-B-B-A... over ``pairs`` rounds, "ours" first in odd rounds."""
    order = []
    for number in range(1, pairs + 1):
        sides = ("ours", "rllib") if number % 2 == 1 else ("rllib", "ours")
        order += [(number, side) for side in sides]
    return order


def steps(quick: bool) -> list[tuple[str, list[str], Path]]:
    """(script, arguments, interpreter) of each benchmark, in order."""
    py = Path(sys.executable)
    xi_seconds = "60" if quick else "300"
    plan = [
        ("bench_sim.py", ["--quick"] if quick else [], py),
        ("bench_transport.py", ["--quick"] if quick else [], py),
        ("bench_learner.py", ["--seconds", "1" if quick else "5", "--profile"], py),
        # scaling: the full model (our main job) with 1, 2 and 4 actors
        ("bench_cluster.py", ["--actors", "1", "2", "4", "--env-steps", "1500" if quick else "15000",
                              "--output", str(HERE / "results_cluster.json")], py),
        ("profile_cluster.py", ["--seconds", "5" if quick else "20", "--warmup", "10" if quick else "20"], py),
    ]
    # the race: the same algorithm as APPO (IMPACT: no MHRA, no PC), 2 actors / 2 env runners
    for number, side in race_order(1 if quick else RACE_PAIRS):
        output = str(HERE / f"results_race_{side}_r{number}.json")
        if side == "ours":
            plan.append(("bench_cluster.py", ["--actors", "2", "--algo", "impact", "--env-steps",
                                              "3000" if quick else "80000", "--output", output], py))
        else:
            plan.append(("bench_rllib.py", ["--seconds", "20" if quick else "120", "--output", output], RLLIB_PYTHON))
    # APPO with its learner in an actor of its own (the rounds have it in the driver)
    plan.append(("bench_rllib.py", ["--seconds", "20" if quick else "120", "--num-learners", "1", "--output",
                                    str(HERE / "results_rllib_learners1.json")], RLLIB_PYTHON))
    for seed in range(1 if quick else XI_SEEDS):
        for side in (("ours", "rllib") if seed % 2 == 0 else ("rllib", "ours")):
            output = str(HERE / f"results_xi_{side}_s{seed}.json")
            xi = ["--xi-only", "--xi-target", str(XI_TARGET), "--xi-seconds", xi_seconds, "--seed", str(seed),
                  "--output", output]
            plan.append(("bench_cluster.py", ["--algo", "impact", *xi], py) if side == "ours"
                        else ("bench_rllib.py", xi, RLLIB_PYTHON))
    return plan


def part_key(script: str, script_args: list[str]) -> str:
    """The name a step's exit code is kept under: its output file where it names one, else its script."""
    if "--output" in script_args:
        return Path(script_args[script_args.index("--output") + 1]).name
    return script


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
    rows += race_rows(results.get("race") or {})
    cluster = results.get("cluster")
    if cluster:
        for run in cluster["runs"]:
            rows.append(_row("5 scaling", f"full model, {run['actors']} actor(s): env steps/s learned from (steady)",
                             run["sampled_env_steps_per_s"], None, "-", "-", None))
            trained = run.get("trained_env_steps_per_s")
            if trained is not None:
                rows.append(_row("5 scaling", f"full model, {run['actors']} actor(s): learner transitions/s in the "
                                 "cluster (steady, every replayed use)", trained, None, "-", ">= 1,000",
                                 trained >= 1000))
            rows.append(_row("5 scaling", f"full model, {run['actors']} actor(s): RSS of all processes, MB",
                             run["rss_total_bytes"] / 2**20, None, "-", "-", None))
            learner = run["processes"].get("learner", {})
            if "update_s" in learner:  # today's definition on parts recorded before it too; results.json keeps it
                learner["overhead_share"] = learner_overhead(learner, run["wall_s"])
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


def race_rows(race: dict[str, Any]) -> list[dict[str, Any]]:
    """Section 4: the race against RLlib's APPO. Throughput: the mean over the A-B-B-A rounds of ours /
    APPO's env steps/s learned from, each round shown; ok only with at least 3 rounds, every one with both
    figures, a mean ratio >= 2 and no round under 1.5. Time to xi: each side's median over its seeds
    (xi_race.race_summary); ok when ours is no slower. A figure missing on either side fails the row."""
    rows: list[dict[str, Any]] = []
    rounds = race.get("rounds", [])
    if rounds:
        pairs = [(one["ours"], one["theirs"]) for one in rounds]
        complete = all(ours is not None and theirs for ours, theirs in pairs)
        ratios = [ours / theirs for ours, theirs in pairs if ours is not None and theirs]
        mean_ratio = float(np.mean(ratios)) if complete else None
        ours_mean = float(np.mean([o for o, _ in pairs])) if complete else None
        theirs_mean = float(np.mean([t for _, t in pairs])) if complete else None
        ok = complete and len(rounds) >= 3 and mean_ratio >= 2 and min(ratios) >= 1.5
        spread = f", ratio {min(ratios):.2f}-{max(ratios):.2f}" if ratios else ""
        row = _row("4 end to end", f"IMPACT, 2 actors, city-earthquake: env steps/s learned from (steady sampled x "
                   f"share of batches used; mean of {len(rounds)} A-B-B-A rounds{spread})", ours_mean, theirs_mean,
                   "RLlib APPO, same env, network and batches", ">= 2 x (every round >= 1.5 x, >= 3 rounds)", ok)
        row["ratio"] = mean_ratio  # the mean of the rounds' ratios, as judged
        if not complete:
            row["ours_text" if any(o is None for o, _ in pairs) else "reference_text"] = "missing in a round"
        rows.append(row)
        for one in rounds:
            rows.append(_row("4 end to end", f"round {one['round']} ({one['order']}): env steps/s learned from",
                             one["ours"], one["theirs"], "RLlib APPO, the same round", "-", None))
        trained = [(one["ours_trained"], one["theirs_trained"]) for one in rounds]
        if all(o is not None and t is not None for o, t in trained):
            rows.append(_row("4 end to end", "IMPACT: transitions/s trained (steady sampled x gets per batch), "
                             "mean of rounds",
                             float(np.mean([o for o, _ in trained])), float(np.mean([t for _, t in trained])),
                             "RLlib APPO", "-", None))
    if race.get("learners1"):
        learned, trained = race["learners1"]
        rows.append(_row("4 end to end", "APPO with num_learners = 1 (a learner actor): env steps/s learned from",
                         learned, None, "-", "-", None))
        rows.append(_row("4 end to end", "APPO with num_learners = 1: transitions/s trained", trained, None, "-",
                         "-", None))
    xi = race.get("xi")
    if xi:
        ours, theirs = xi["ours"], xi["theirs"]
        row = _row("4 end to end", f"time to xi >= {XI_TARGET} on tiny, s, median of {ours['seeds']} / "
                   f"{theirs['seeds']} seeds (lower is better)", ours["median_s"], theirs["median_s"],
                   "RLlib APPO", "<= RLlib", _no_slower(ours, theirs, XI_SEEDS))
        for side, summary in (("ours", ours), ("reference", theirs)):
            row[f"{side}_text"] = _race_text(summary)
        rows.append(row)
    return rows


def _race_text(summary: dict[str, Any]) -> str:
    """A side's median and spread as the table shows them."""
    if summary["seeds"] == 0:
        return "missing"
    spread = (f" ({summary['min_s']:.0f}-{summary['max_s']:.0f}, {summary['reached']}/{summary['seeds']} reached)"
              if summary["reached"] else f" (0/{summary['seeds']} reached)")
    head = f"{summary['median_s']:.0f}" if summary["median_s"] is not None else f"not reached in {summary['cap_s']:.0f}"
    return head + spread


def _no_slower(ours: dict[str, Any], theirs: dict[str, Any], seeds: int) -> bool:
    """Ours reached the xi no later than APPO at the median. Fewer than ``seeds`` seeds on a side (a part
    missing) fails, and so does a race neither side finished: there is nothing to judge ours by."""
    if ours["seeds"] < seeds or theirs["seeds"] < seeds:
        return False
    if ours["median_s"] is None:
        return False
    return theirs["median_s"] is None or ours["median_s"] <= theirs["median_s"]


def one_definition(figures: dict[str, Any] | None) -> tuple[float | None, float | None]:
    """(env steps/s learned from, transitions/s trained) of one side's throughput run, by one definition
    from the counts both sides record the same way (``buffer``: batches put in the RER or circular
    buffer, batches used at least once, gets): the steady sampled rate times the share of batches used at
    least once, and times the gets per batch put. (None, None) without those counts: a figure missing."""
    if not figures or not figures.get("buffer") or not figures["buffer"].get("batches_put"):
        return None, None
    buffer, sampled = figures["buffer"], figures["sampled_env_steps_per_s"]
    return (sampled * buffer["batches_used"] / buffer["batches_put"],
            sampled * buffer["gets"] / buffer["batches_put"])


def load_race(quick: bool) -> dict[str, Any]:
    """The race's part files: each round's steady throughput of both sides, and each side's time-to-xi
    seeds summarised (xi_race.race_summary). A part that did not run counts as missing (None)."""
    rounds = []
    for number in sorted({n for n, _ in race_order(1 if quick else RACE_PAIRS)}):
        ours, theirs = load(f"results_race_ours_r{number}.json"), load(f"results_race_rllib_r{number}.json")
        run = (ours or {}).get("runs", [None])[0] if ours else None
        learned, trained = one_definition(run)
        their_learned, their_trained = one_definition((theirs or {}).get("throughput"))
        rounds.append({"round": number, "order": "ours first" if number % 2 == 1 else "APPO first",
                       "ours": learned, "ours_trained": trained, "theirs": their_learned,
                       "theirs_trained": their_trained})
    xi: dict[str, Any] = {}
    for side in ("ours", "rllib"):
        entries = [part["time_to_xi"] for seed in range(1 if quick else XI_SEEDS)
                   if (part := load(f"results_xi_{side}_s{seed}.json")) and part.get("time_to_xi")]
        cap = entries[0]["seconds_cap"] if entries else 0.0
        xi["ours" if side == "ours" else "theirs"] = race_summary([e["seconds_to_xi"] for e in entries], cap)
    learners1 = load("results_rllib_learners1.json")
    return {"rounds": rounds, "xi": xi,
            "learners1": one_definition(learners1.get("throughput")) if learners1 else None}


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
        parts[part_key(script, script_args)] = code
    results: dict[str, Any] = {
        "finished_utc": datetime.now(UTC).isoformat(timespec="seconds"), "quick": args.quick,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
                    "load_average_1min_at_end": os.getloadavg()[0]},
        "parts": parts, "wall_s": round(time.perf_counter() - started, 1),
        **{key: load(name) for key, name in PARTS.items()}, "race": load_race(args.quick),
    }
    write_sim_profiles(results["sim"])
    write_report(results)
    return 0 if all(code == 0 for code in parts.values()) else 1


PARTS = {"sim": "results_sim.json", "transport": "results_transport.json", "learner": "results_learner.json",
         "cluster": "results_cluster.json"}
"""Parts read by name; the race's (results_race_*, results_xi_*) are read by load_race."""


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
    results["race"] = load_race(bool(previous.get("quick")))
    write_report(results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
