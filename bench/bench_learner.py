"""Learner updates and actor inference per second on this machine's CPUs (prints a table; not a test).

    .venv/bin/python bench/bench_learner.py [--threads 2] [--seconds 5]

Full model (MHRA and PC) and the plain CNN (use_mhra=False, use_pc=False) on the default
(2, 10, 50, 50) observation with U = 2 and 5 x 8 x 5 actions; one learner batch is the paper's 150
transitions (10 sequences of 15 steps), actor batches are 16 observations.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from disastervc.common.algos.batch import TrajectoryBatch
from disastervc.common.algos.config import make_algo_config
from disastervc.common.algos.learner import Learner
from disastervc.common.algos.policy import ActorPolicy

OBS_SHAPE = (2, 10, 50, 50)
N_UVS = 2
ACTION_DIMS = (5, 8, 5)
ACTOR_BATCH = 16


def random_batch(rng: np.random.Generator, steps: int, sequences: int) -> TrajectoryBatch:
    # sparse like a real observation: obstacles, a few UVs and PoIs
    obs = (rng.random((steps + 1, sequences, *OBS_SHAPE)) < 0.05).astype(np.float32) * 0.5
    actions = np.stack([rng.integers(0, d, size=(steps, sequences, N_UVS)) for d in ACTION_DIMS], axis=-1)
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


def bench(name: str, overrides: dict, seconds: float, threads: int) -> tuple[str, int, tuple, tuple]:
    config = make_algo_config("drl-disastervc", **overrides)
    rng = np.random.default_rng(0)
    learner = Learner(config, OBS_SHAPE, N_UVS, ACTION_DIMS)
    batch = random_batch(rng, config.unroll_length, config.sequences_per_batch)
    learn_rate = timed_rate(lambda: learner.update(batch), batch.n_transitions, seconds, threads)
    policy = ActorPolicy(OBS_SHAPE, N_UVS, ACTION_DIMS, config)
    obs = batch.obs[0, :1].repeat(ACTOR_BATCH, axis=0)
    act_rate = timed_rate(lambda: policy.act(obs, rng), ACTOR_BATCH, seconds, threads)
    n_params = sum(p.numel() for p in learner.model.parameters())
    return name, n_params, learn_rate, act_rate


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=5.0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    load_before = os.getloadavg()[0]
    rows = [bench("full (MHRA + PC)", {}, args.seconds, args.threads),
            bench("plain CNN", {"use_mhra": False, "use_pc": False}, args.seconds, args.threads)]
    print(f"torch {torch.__version__}, {args.threads} threads, obs {OBS_SHAPE}, U={N_UVS}, "
          f"actions {ACTION_DIMS}, learner batch 150 transitions, actor batch {ACTOR_BATCH}")
    print(f"1-minute load average before: {load_before:.2f}, after: {os.getloadavg()[0]:.2f} "
          f"(other processes competing for the {os.cpu_count()} cores)")
    print(f"{'model':<18} {'params':>9}   {'learner transitions/s':^30}   {'actor obs/s':^30}")
    print(f"{'':<18} {'':>9}   {'median':>9} {'best':>9} {'cpu-est':>9}   {'median':>9} {'best':>9} {'cpu-est':>9}")
    for name, n_params, learn, act in rows:
        print(f"{name:<18} {n_params:>9,}   " + " ".join(f"{v:>9,.0f}" for v in learn) + "   "
              + " ".join(f"{v:>9,.0f}" for v in act))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
