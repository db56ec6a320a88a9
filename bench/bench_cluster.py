"""End to end: env steps/s consumed by the learner in `dvc-cluster up` with N actors, and where each
process's time goes (env stepping and network compute against framework overhead).

Run: ``.venv/bin/python bench/bench_cluster.py [--actors 2] [--env-steps 6000] [--scene city-earthquake]``;
writes bench/results_cluster.json. It starts a real cluster (separate processes, loopback ZeroMQ).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from disastervc.services.coordinator.scrape import parse_samples, total

RESULTS_PATH = Path(__file__).with_name("results_cluster.json")


def run_cluster(actors: int, env_steps: int, scene: str, run_dir: Path) -> dict:
    subprocess.run([sys.executable, "-m", "disastervc.services.coordinator", "up", "--scene", scene,
                    "--actors", str(actors), "--total-env-steps", str(env_steps), "--run-dir", str(run_dir),
                    "--eval-episodes", "0", "--quiet"], check=True, capture_output=True, timeout=1800)
    return json.loads((run_dir / "summary.json").read_text())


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
        figures["overhead_share"] = max(0.0, figures["cpu_s"] - update_s) / figures["cpu_s"] if figures["cpu_s"] else 0
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--actors", type=int, nargs="+", default=[2])
    parser.add_argument("--env-steps", type=int, default=6000)
    parser.add_argument("--scene", default="city-earthquake")
    parser.add_argument("--output", type=Path, default=RESULTS_PATH)
    args = parser.parse_args()
    results = []
    for actors in args.actors:
        with tempfile.TemporaryDirectory() as folder:
            run_dir = Path(folder) / "run"
            summary = run_cluster(actors, args.env_steps, args.scene, run_dir)
            processes = {name: process_figures(run_dir, name) for name in summary["processes"]}
        learner = processes["learner"]
        results.append({"actors": actors, "wall_s": summary["wall_s"], "env_steps_sent": summary["env_steps"],
                        "consumed_env_steps_per_s": learner["transitions"] / summary["wall_s"],
                        "updates": summary["updates"], "processes": processes})
    args.output.write_text(json.dumps({"scene": args.scene, "runs": results}, indent=1) + "\n")
    print(f"scene {args.scene}; the wall time includes process start-up (torch import) and shutdown")
    print(f"{'actors':>6} {'consumed env steps/s':>21} {'updates':>8} | {'process':<8} {'RSS MB':>7} "
          f"{'CPU s':>6} {'overhead':>9}")
    for run in results:
        for index, (name, figures) in enumerate(run["processes"].items()):
            head = (f"{run['actors']:>6} {run['consumed_env_steps_per_s']:>21,.0f} {run['updates']:>8}" if index == 0
                    else " " * 37)
            overhead = f"{figures['overhead_share']:.1%}" if "overhead_share" in figures else "-"
            print(f"{head} | {name:<8} {figures['rss_bytes'] / 2**20:>7,.0f} {figures['cpu_s']:>6.1f} {overhead:>9}")
    print("overhead: actors (encode + other) / (env + policy + encode + other), waiting for the replay left "
          "out; "
          "learner (CPU - update) / CPU. "
          "Target: under 10%.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
