"""Learner updates and actor inference per second on this machine's CPUs (prints a table; not a test).

    .venv/bin/python bench/bench_learner.py [--threads 2] [--seconds 5]

Writes bench/results_learner.json. Beside each learner rate stands the FLOP/s it achieves (FLOPs of one
update counted by torch's FlopCounterMode, forward and backward) against a float32 matmul ceiling
measured in the same run with the same threads.

The paper's 3D CNN, full (MHRA and PC) and plain (use_mhra=False, use_pc=False), and the egocentric
network (architecture "ego", the default), full and plain, on the default
(2, 10, 50, 50) observation with U = 2 and 5 x 8 x 5 actions; one learner batch is the paper's 150
transitions (10 sequences of 15 steps), actor batches are 16 observations.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from disastervc.common.algos.batch import TrajectoryBatch
from disastervc.common.algos.config import make_algo_config
from disastervc.common.algos.learner import Learner
from disastervc.common.algos.policy import ActorPolicy
from disastervc.common.sim.batched import BatchedDisasterSim

OBS_SHAPE = (2, 10, 50, 50)
N_UVS = 2
ACTION_DIMS = (5, 8, 5)
ACTOR_BATCH = 16
RESULTS_PATH = Path(__file__).with_name("results_learner.json")
MATMUL_SIZES = (512, 1024, 2048)


def random_batch(rng: np.random.Generator, steps: int, sequences: int) -> TrajectoryBatch:
    """Real city-earthquake observations under random actions (the ego network reads the UVs' markers)."""
    envs = BatchedDisasterSim("city-earthquake", n_envs=sequences)
    obs = np.empty((steps + 1, sequences, *OBS_SHAPE), dtype=np.float32)
    obs[0] = envs.reset(seed=int(rng.integers(2**31)))
    actions = np.stack([rng.integers(0, d, size=(steps, sequences, N_UVS)) for d in ACTION_DIMS], axis=-1)
    for t in range(steps):
        obs[t + 1] = envs.step(actions[t].reshape(sequences, -1))[0]
    return TrajectoryBatch(obs=obs, actions=actions.reshape(steps, sequences, -1).astype(np.int64),
                           rewards=rng.normal(size=(steps, sequences)).astype(np.float32),
                           behaviour_logp=np.full((steps, sequences), -6.0, dtype=np.float32),
                           dones=rng.random((steps, sequences)) < 0.05,
                           weight_version=np.zeros(sequences, dtype=np.int64))


def timed_rate(work, items_per_call: int, seconds: float, threads: int, windows: int = 5
               ) -> tuple[float, float, float]:
    """Items per second: (median window, best window, CPU-time estimate). Other processes on a
    2-core machine can stall a window badly, so the best window and the CPU-time estimate (items per
    CPU second of this process, times ``threads``: what an idle machine would give if the threads
    scale) are printed beside the median."""
    for _ in range(3):  # warm-up: first calls allocate and tune kernels
        work()
    rates = []
    total_items, cpu_start = 0, time.process_time()
    for _ in range(windows):
        calls, start = 0, time.perf_counter()
        while calls == 0 or time.perf_counter() - start < seconds / windows:
            work()
            calls += 1
        rates.append(calls * items_per_call / (time.perf_counter() - start))
        total_items += calls * items_per_call
    cpu_rate = total_items / (time.process_time() - cpu_start) * threads
    return float(np.median(rates)), max(rates), cpu_rate


def matmul_ceiling(seconds: float, threads: int) -> float:
    """FLOP/s of float32 (N x N) @ (N x N) matmuls, the best window of any N in MATMUL_SIZES: what the
    cores give a dense kernel."""
    best_flops = 0.0
    for n in MATMUL_SIZES:
        a, b = torch.randn(n, n), torch.randn(n, n)
        _, best, _ = timed_rate(lambda a=a, b=b: a @ b, 1, seconds / len(MATMUL_SIZES), threads)
        best_flops = max(best_flops, best * 2 * n**3)
    return best_flops


def update_flops(learner: Learner, batch: TrajectoryBatch) -> int:
    """FLOPs of one learner update (every forward and backward pass of it), counted by torch."""
    with FlopCounterMode(display=False) as counter:
        learner.update(batch)
    return int(counter.get_total_flops())


def bench(name: str, overrides: dict, seconds: float, threads: int) -> dict:
    config = make_algo_config("drl-disastervc", **overrides)
    rng = np.random.default_rng(0)
    learner = Learner(config, OBS_SHAPE, N_UVS, ACTION_DIMS)
    batch = random_batch(rng, config.unroll_length, config.sequences_per_batch)
    learn_rate = timed_rate(lambda: learner.update(batch), batch.n_transitions, seconds, threads)
    flops = update_flops(learner, batch)
    policy = ActorPolicy(OBS_SHAPE, N_UVS, ACTION_DIMS, config)
    obs = batch.obs[0, :1].repeat(ACTOR_BATCH, axis=0)
    act_rate = timed_rate(lambda: policy.act(obs, rng), ACTOR_BATCH, seconds, threads)
    n_params = sum(p.numel() for p in learner.model.parameters())
    return {"model": name, "params": n_params,
            "learner_transitions_per_s": dict(zip(RATE_KEYS, learn_rate, strict=True)),
            "actor_obs_per_s": dict(zip(RATE_KEYS, act_rate, strict=True)), "flops_per_update": flops,
            "achieved_flop_per_s": flops * learn_rate[0] / batch.n_transitions}


RATE_KEYS = ("median", "best", "cpu_estimate")
PROFILE_DIR = Path(__file__).with_name("profiles")


def write_profile(name: str, overrides: dict, path: Path, updates: int = 5) -> None:
    """torch.profiler's table of ``updates`` learner updates (self CPU time per operator) into ``path``."""
    config = make_algo_config("drl-disastervc", **overrides)
    learner = Learner(config, OBS_SHAPE, N_UVS, ACTION_DIMS)
    batch = random_batch(np.random.default_rng(0), config.unroll_length, config.sequences_per_batch)
    for _ in range(2):
        learner.update(batch)
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as profiler:
        for _ in range(updates):
            learner.update(batch)
    table = profiler.key_averages().table(sort_by="self_cpu_time_total", row_limit=25)
    path.parent.mkdir(exist_ok=True)
    path.write_text(f"# {name}: {updates} learner updates of {batch.n_transitions} transitions, "
                    f"torch {torch.__version__}, {torch.get_num_threads()} threads\n{table}\n")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--output", type=Path, default=RESULTS_PATH)
    parser.add_argument("--profile", action="store_true", help=f"also write torch profiler tables to {PROFILE_DIR}")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    load_before = os.getloadavg()[0]
    rows = [bench("full (MHRA + PC)", {"architecture": "paper"}, args.seconds, args.threads),
            bench("plain CNN", {"architecture": "paper", "use_mhra": False, "use_pc": False}, args.seconds,
                  args.threads),
            bench("ego full", {}, args.seconds, args.threads),
            bench("ego plain", {"use_mhra": False, "use_pc": False}, args.seconds, args.threads)]
    ceiling = matmul_ceiling(args.seconds, args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, obs {OBS_SHAPE}, U={N_UVS}, "
          f"actions {ACTION_DIMS}, learner batch 150 transitions, actor batch {ACTOR_BATCH}")
    print(f"1-minute load average before: {load_before:.2f}, after: {os.getloadavg()[0]:.2f} "
          f"(other processes competing for the {os.cpu_count()} cores)")
    print(f"{'model':<18} {'params':>9}   {'learner transitions/s':^30}   {'actor obs/s':^30}   "
          f"{'GFLOP/s':>8} {'of matmul':>9}")
    print(f"{'':<18} {'':>9}   {'median':>9} {'best':>9} {'cpu-est':>9}   {'median':>9} {'best':>9} {'cpu-est':>9}")
    for row in rows:
        learn, act = row["learner_transitions_per_s"], row["actor_obs_per_s"]
        print(f"{row['model']:<18} {row['params']:>9,}   " + " ".join(f"{learn[k]:>9,.0f}" for k in RATE_KEYS)
              + "   " + " ".join(f"{act[k]:>9,.0f}" for k in RATE_KEYS)
              + f"   {row['achieved_flop_per_s'] / 1e9:>8.1f} {row['achieved_flop_per_s'] / ceiling:>9.1%}")
    print(f"matmul ceiling (best of N in {MATMUL_SIZES}, float32, {args.threads} threads): "
          f"{ceiling / 1e9:.1f} GFLOP/s; "
          f"targets: learner >= 1,000 transitions/s and actor >= 1,000 obs/s on the full model")
    results = {"torch": torch.__version__, "threads": args.threads, "load_average_before": load_before,
               "load_average_after": os.getloadavg()[0], "matmul_flop_per_s": ceiling, "models": rows,
               "targets": {"learner_transitions_per_s": 1000, "actor_obs_per_s": 1000}}
    args.output.write_text(json.dumps(results, indent=1) + "\n")
    if args.profile:
        write_profile("full (MHRA + PC)", {"architecture": "paper"}, PROFILE_DIR / "learner_full.txt")
        write_profile("plain CNN", {"architecture": "paper", "use_mhra": False, "use_pc": False},
                      PROFILE_DIR / "learner_plain.txt")
        print(f"profiles in {PROFILE_DIR}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
