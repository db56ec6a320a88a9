"""Measure what common/experiments/budget.py assumes: seconds per env step of each learned row's training
(the serial trainer, as dvc-experiment runs it) and seconds per slot of each policy's evaluation, and
print them beside the constants there.

    .venv/bin/python tools/step_costs.py                      # city-earthquake, 2k- and 10k-step runs
    .venv/bin/python tools/step_costs.py --scene tiny --short 200 --long 600     # a quick look

Each row's training rate is the difference of two runs (``--short`` and ``--long`` env steps), so building
the envs and the first batches do not count. Run it on idle cores: a shared CPU measures the other work.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from disastervc.common.evaluation import evaluate, make_policy_factory
from disastervc.common.experiments import budget
from disastervc.common.experiments.plans import RunSpec
from disastervc.common.experiments.presets import CPU
from disastervc.common.training.config import TrainConfig
from disastervc.common.training.learned_policies import register_learned_policies
from disastervc.common.training.serial import SerialTrainer

ROWS: tuple[tuple[str, str, dict[str, Any]], ...] = (
    ("drl-disastervc", "full", {}), ("drl-disastervc", "w/o PC", {"use_pc": False}),
    ("drl-disastervc", "w/o MHRA", {"use_mhra": False}),
    ("drl-disastervc", "w/o PC, MHRA", {"use_pc": False, "use_mhra": False}),
    ("impala", "impala", {}), ("impact", "impact", {}), ("ca2c", "ca2c", {}))
"""(algorithm, label, AlgoConfig overrides) of every learned row of section 6's experiments."""


def assumed_s_per_step(algo: str, overrides: dict[str, Any], scene: str) -> float:
    """What budget.py estimates for this row at U = 2 (the estimate the experiments are sized by)."""
    spec = RunSpec(experiment="main", label=algo, algo=algo, scene=scene, algo_overrides=dict(overrides))
    return budget.training_s_per_step(spec)


def train(algo: str, overrides: dict[str, Any], scene: str, steps: int, run_dir: Path) -> float:
    config = TrainConfig(algo=algo, scene=scene, total_env_steps=steps, run_dir=str(run_dir), seed=0, actors=CPU.actors,
                         eval_episodes=0, checkpoint_every_updates=10**9, algo_overrides=overrides)
    started = time.perf_counter()
    SerialTrainer(config, show_progress=False).run()
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", default="city-earthquake")
    parser.add_argument("--short", type=int, default=2000, help="env steps of the first run of each row")
    parser.add_argument("--long", type=int, default=10000, help="env steps of the second run of each row")
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per policy")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (dvc-experiment --jobs 1: all cores)")
    args = parser.parse_args()
    if not 0 < args.short < args.long:
        parser.error("--short and --long must satisfy 0 < short < long")
    torch.set_num_threads(args.threads)
    register_learned_policies()
    print("| row | measured s/step | steps/s | budget.py s/step | ratio |\n|---|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as folder:
        checkpoints: dict[str, Path] = {}
        first_algo, _, first_overrides = ROWS[0]
        train(first_algo, first_overrides, args.scene, args.short, Path(folder) / "warm-up")  # imports, allocations
        for algo, label, overrides in ROWS:
            short = train(algo, overrides, args.scene, args.short, Path(folder) / f"{label}-short")
            long_dir = Path(folder) / f"{label}-long"
            long = train(algo, overrides, args.scene, args.long, long_dir)
            assumed = assumed_s_per_step(algo, overrides, args.scene)
            if long <= short:
                print(f"| {algo} {label} | not resolved: the longer run took no longer, raise --long | | "
                      f"{assumed:.2e} | |", flush=True)
            else:
                per_step = (long - short) / (args.long - args.short)
                print(f"| {algo} {label} | {per_step:.2e} | {1 / per_step:,.0f} | {assumed:.2e} | "
                      f"{per_step / assumed:.2f} |", flush=True)
            checkpoints.setdefault(algo, long_dir / "checkpoints" / "latest.pth")
        print("\n| policy | measured s/slot | budget.py s/slot |\n|---|---:|---:|")
        for algo in ("random", "sp-ga", "drl-disastervc", "impala"):
            learned = algo in checkpoints
            factory = make_policy_factory(algo, checkpoint=checkpoints[algo], device="cpu") if learned \
                else make_policy_factory(algo)
            started = time.perf_counter()
            result = evaluate(factory, args.scene, episodes=args.episodes, seed=0, progress=False, algo=algo)
            wall = time.perf_counter() - started
            per_slot = wall / sum(episode.slots for episode in result.episodes)
            assumed = budget.LEARNED_EVAL_SECONDS_PER_SLOT if learned else budget.EVAL_SECONDS_PER_SLOT[algo]
            print(f"| {algo} | {per_slot:.2e} | {assumed:.2e} |", flush=True)


if __name__ == "__main__":
    main()
