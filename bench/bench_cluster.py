"""End to end: env steps/s consumed by the learner in `dvc-cluster up` with N actors, where each process's
time and memory go, and the wall time the cluster takes to reach a fixed xi on the tiny scene.

Run: ``.venv/bin/python bench/bench_cluster.py [--actors 1 2 4] [--env-steps 6000] [--algo impact]
[--xi-target 0.2] [--xi-only --seed 1]``; writes bench/results_cluster.json. It starts real clusters
(separate processes, loopback ZeroMQ) and reads their ``summary.json``, ``metrics/*.prom``,
``timeline.jsonl`` and, for time to xi, the actors' episode logs.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from xi_race import read_episode_lines, seconds_to_xi, xi_curve  # bench/, beside this script

from disastervc.services.coordinator.scrape import parse_samples, total

RESULTS_PATH = Path(__file__).with_name("results_cluster.json")


RACE_ALGO_SETTINGS = '[algo]\narchitecture = "paper"\nreward_normalization = false\nnormalize_advantages = false\n'
"""Our side of the race as APPO can be set: the paper's 3D CNN (the network bench_rllib wraps), and
neither the running return normalisation nor the advantage normalisation, which APPO has no option for
(without them IMPACT still reached the race's xi on tiny: 130 s against 103 s with them, one seed each,
on busy cores)."""


def cluster_command(algo: str, actors: int, env_steps: int, scene: str, run_dir: Path) -> list[str]:
    """The run, with RACE_ALGO_SETTINGS."""
    run_dir.mkdir(parents=True, exist_ok=True)
    config = run_dir.with_name(run_dir.name + ".toml")
    config.write_text(RACE_ALGO_SETTINGS)
    return [sys.executable, "-m", "disastervc.services.coordinator", "up", "--config", str(config), "--algo", algo,
            "--scene", scene, "--actors", str(actors), "--total-env-steps", str(env_steps), "--run-dir",
            str(run_dir), "--overwrite", "--eval-episodes", "0", "--quiet"]


def read_timeline(run_dir: Path) -> list[dict[str, Any]]:
    path = run_dir / "timeline.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def steady_rates(timeline: list[dict[str, Any]]) -> dict[str, float]:
    """Env steps/s sampled and learner transitions/s over the second half of the time from the first
    update to the last scrape: start-up, and the burst while the actors fill the replay and the socket
    queues, left out. Once the queues are full the actors only send as fast as the learner takes, so the
    sampled rate is then the rate at which new env steps are learned from."""
    first = next((line for line in timeline if line["updates"] > 0), None)
    if first is None or timeline[-1]["wall_s"] <= first["wall_s"]:
        return {"sampled_env_steps_per_s": 0.0, "trained_env_steps_per_s": 0.0, "steady_window_s": 0.0}
    middle = (first["wall_s"] + timeline[-1]["wall_s"]) / 2
    start = next(line for line in timeline if line["wall_s"] >= middle)
    span = timeline[-1]["wall_s"] - start["wall_s"]
    if span <= 0:
        return {"sampled_env_steps_per_s": 0.0, "trained_env_steps_per_s": 0.0, "steady_window_s": 0.0}
    return {"sampled_env_steps_per_s": (timeline[-1]["env_steps"] - start["env_steps"]) / span,
            "trained_env_steps_per_s": (timeline[-1]["transitions"] - start["transitions"]) / span,
            "steady_window_s": span}


def process_figures(run_dir: Path, name: str) -> dict:
    text = (run_dir / "metrics" / f"{name}.prom").read_text()
    samples = parse_samples(text)
    figures = {"rss_bytes": total(samples, "process_resident_memory_bytes"),
               "cpu_s": total(samples, "process_cpu_seconds_total")}
    if name.startswith("actor"):
        parts = {part: total(samples, "dvc_actor_seconds_total", part=part)
                 for part in ("env", "policy", "encode", "other", "waiting")}
        busy = sum(parts.values()) - parts["waiting"]  # waiting for the replay is idle time
        figures.update({f"{k}_s": v for k, v in parts.items()})
        figures["overhead_share"] = (parts["encode"] + parts["other"]) / busy if busy else 0.0
    if name == "learner":
        update_s = total(samples, "dvc_learner_update_seconds_total")
        wait_s = total(samples, "dvc_learner_wait_seconds_total")
        figures.update({"update_s": update_s, "wait_s": wait_s,
                        "transitions": total(samples, "dvc_learner_transitions_total")})
    return figures


def learner_overhead(learner: dict[str, float], wall_s: float) -> float:
    """The learner's share of its busy wall time spent outside updates: 1 - update / (run wall - waiting
    for batches), start-up and stop included (so an upper bound). Wall seconds on both sides: the target
    pass runs in a thread of its own (Learner.overlap_target_pass), so the process's CPU seconds count two
    threads and (CPU - update) / CPU read 0 where the update overlapped."""
    busy = wall_s - learner["wait_s"]
    return max(0.0, busy - learner["update_s"]) / busy if busy > 0 else 0.0


def throughput_run(algo: str, actors: int, env_steps: int, scene: str) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as folder:
        run_dir = Path(folder) / "run"
        subprocess.run(cluster_command(algo, actors, env_steps, scene, run_dir), check=True, capture_output=True,
                       timeout=1800)
        summary = json.loads((run_dir / "summary.json").read_text())
        processes = {name: process_figures(run_dir, name) for name in summary["processes"]}
        timeline = read_timeline(run_dir)
        buffer = replay_uses(run_dir)
    learner = processes["learner"]
    learner["overhead_share"] = learner_overhead(learner, summary["wall_s"])
    return {"algo": algo, "actors": actors, "wall_s": summary["wall_s"], "env_steps_sent": summary["env_steps"],
            "consumed_env_steps_per_s": learner["transitions"] / summary["wall_s"], **steady_rates(timeline),
            "updates": summary["updates"], "processes": processes, "buffer": buffer,
            "rss_total_bytes": sum(p["rss_bytes"] for p in processes.values())}


def replay_uses(run_dir: Path) -> dict[str, float] | None:
    """The RER's counts as RLlib's instrumented circular buffer gives them (bench_rllib.buffer_uses):
    batches put (accepted into the RER), batches used at least once (served for a first time: the uses
    histogram's first bucket) and gets (every use). None if the replay left no metrics (synchronous runs)."""
    path = run_dir / "metrics" / "replay.prom"
    if not path.exists():
        return None
    samples = parse_samples(path.read_text())
    return {"batches_put": total(samples, "dvc_replay_intake_batches_total", outcome="accepted"),
            "batches_used": total(samples, "dvc_replay_uses_per_batch_bucket", le="1.0"),
            "gets": total(samples, "dvc_replay_uses_per_batch_count")}


def time_to_xi(algo: str, actors: int, scene: str, xi_target: float, seconds: float, seed: int = 0
               ) -> dict[str, Any]:
    """Train until the mean xi of the last XI_WINDOW finished episodes reaches ``xi_target`` (or ``seconds``
    pass), timed from the coordinator's launch, read from the actors' episode logs (RUN_DIR/episodes/) by
    xi_race.seconds_to_xi, as RLlib's side is; the cluster is stopped with SIGINT like a user's Ctrl-C."""
    with tempfile.TemporaryDirectory() as folder:
        run_dir = Path(folder) / "run"
        command = [*cluster_command(algo, actors, 10**9, scene, run_dir), "--seed", str(seed)]
        started = time.time()
        process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        reached, lines = None, []
        deadline = time.monotonic() + seconds
        try:
            while time.monotonic() < deadline and reached is None and process.poll() is None:
                time.sleep(1.0)
                lines = read_episode_lines(sorted((run_dir / "episodes").glob("*.jsonl")))
                reached = seconds_to_xi(lines, started, xi_target)
        finally:
            process.send_signal(signal.SIGINT)
            try:
                process.wait(timeout=120)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
    if reached is not None and reached > seconds:  # reached between the last read and the deadline's
        reached = None
    return {"algo": algo, "actors": actors, "scene": scene, "seed": seed, "xi_target": xi_target,
            "seconds_cap": seconds, "seconds_to_xi": reached, "episodes": len(lines),
            "xi_curve": xi_curve(lines, started)}


def print_report(results: dict[str, Any]) -> None:
    print(f"scene {results['scene']}, algo {results['algo']}; learner/s = learner transitions (each replayed use) / "
          f"wall, start-up included; steady = env steps/s sent in the second half of the run (queues full)")
    print(f"{'actors':>6} {'learner/s':>10} {'steady sampled/s':>16} {'updates':>8} | {'process':<8} {'RSS MB':>7} "
          f"{'CPU s':>6} {'overhead':>9}")
    for run in results["runs"]:
        for index, (name, figures) in enumerate(run["processes"].items()):
            head = (f"{run['actors']:>6} {run['consumed_env_steps_per_s']:>10,.0f} "
                    f"{run['sampled_env_steps_per_s']:>16,.0f} {run['updates']:>8}" if index == 0 else " " * 43)
            overhead = f"{figures['overhead_share']:.1%}" if "overhead_share" in figures else "-"
            print(f"{head} | {name:<8} {figures['rss_bytes'] / 2**20:>7,.0f} {figures['cpu_s']:>6.1f} {overhead:>9}")
    print("overhead: actors (encode + other) / (env + policy + encode + other), waiting for the replay left "
          "out; learner 1 - update / (wall - waiting), start-up included. Target: under 10%.")
    if "time_to_xi" in results:
        entry = results["time_to_xi"]
        reached = entry["seconds_to_xi"]
        outcome = f"{reached:.0f} s" if reached is not None else f"not reached in {entry['seconds_cap']:.0f} s"
        print(f"time to xi >= {entry['xi_target']:.5f} on {entry['scene']} ({entry['algo']}, "
              f"{entry['actors']} actors): {outcome}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--actors", type=int, nargs="+", default=[2])
    parser.add_argument("--env-steps", type=int, default=6000)
    parser.add_argument("--scene", default="city-earthquake")
    parser.add_argument("--algo", default="drl-disastervc")
    parser.add_argument("--xi-target", type=float, default=None, help="also time a run on --xi-scene to this xi")
    parser.add_argument("--xi-scene", default="tiny")
    parser.add_argument("--xi-seconds", type=float, default=300.0)
    parser.add_argument("--xi-only", action="store_true", help="only the time-to-xi run (needs --xi-target)")
    parser.add_argument("--seed", type=int, default=0, help="training seed of the time-to-xi run")
    parser.add_argument("--output", type=Path, default=RESULTS_PATH)
    args = parser.parse_args()
    if args.xi_only and args.xi_target is None:
        parser.error("--xi-only needs --xi-target")
    results: dict[str, Any] = {"scene": args.scene, "algo": args.algo, "runs": [] if args.xi_only else
                               [throughput_run(args.algo, n, args.env_steps, args.scene) for n in args.actors]}
    if args.xi_target is not None:
        results["time_to_xi"] = time_to_xi(args.algo, 2, args.xi_scene, args.xi_target, args.xi_seconds, args.seed)
    args.output.write_text(json.dumps(results, indent=1) + "\n")
    print_report(results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
