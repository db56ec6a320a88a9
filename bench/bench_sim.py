"""Simulator throughput on one core: one DisasterSimEnv, BatchedDisasterSim, and the floor set by
merely writing the observation array. Prints a table beside the targets, a cProfile of the hottest
functions, and writes the figures to bench/results_sim.json.

Rates are per wall-clock second and, in brackets, per second of this process's CPU time: on a
machine shared with other jobs the wall-clock figure drops while the CPU figure stays close to
what an idle core gives.

    .venv/bin/python bench/bench_sim.py            # full run, about 10 s
    .venv/bin/python bench/bench_sim.py --quick    # a few seconds, for a smoke check
"""

import os

# Single core: BLAS / OpenMP pools must be sized before NumPy is first imported.
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
                  "VECLIB_MAXIMUM_THREADS"):
    os.environ[_variable] = "1"

import cProfile  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import pstats  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import click  # noqa: E402
import numpy as np  # noqa: E402

from disastervc.common.sim import BatchedDisasterSim, DisasterSimEnv  # noqa: E402

TARGET_SINGLE_STEPS_PER_S = 10_000.0
TARGET_BATCHED_ENV_STEPS_PER_S = 30_000.0
DEFAULT_RESULTS = Path(__file__).with_name("results_sim.json")


@dataclass(frozen=True)
class BenchConfig:
    """What to measure. The defaults are the paper's setting (U = 2, P = 250, the 1000 m city)."""

    scene: str = "city-earthquake"
    single_steps: int = 3000
    """Steps of the one-env loop (autoreset with env.reset when an episode ends)."""
    batched_steps: int = 300
    """Batched steps per batch size (so N * batched_steps env-steps)."""
    batch_sizes: tuple[int, ...] = (8, 32, 64)
    copy_repeats: int = 2000
    profile_steps: int = 1500
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("single_steps", "batched_steps", "copy_repeats", "profile_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not self.batch_sizes or min(self.batch_sizes) < 1:
            raise ValueError(f"batch_sizes must be positive integers, got {self.batch_sizes}")


def _single_loop(env: DisasterSimEnv, actions: np.ndarray) -> None:
    env.reset()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()


def _rates(run: Any, count: int) -> tuple[float, float]:
    """``count / seconds`` of ``run()`` by the wall clock and by this process's CPU time."""
    wall, cpu = time.perf_counter(), time.process_time()
    run()
    return count / (time.perf_counter() - wall), count / (time.process_time() - cpu)


def bench_single(config: BenchConfig) -> tuple[float, float]:
    """Steps per second (wall, CPU) of one raw DisasterSimEnv (no gym.make wrappers), random actions,
    obs included."""
    env = DisasterSimEnv(config.scene)
    rng = np.random.default_rng(config.seed)
    actions = rng.integers(0, env.action_space.nvec, size=(config.single_steps, len(env.action_space.nvec)))
    _single_loop(env, actions[: min(100, len(actions))])  # warm caches and lazy imports
    return _rates(lambda: _single_loop(env, actions), config.single_steps)


def bench_batched(config: BenchConfig, n_envs: int) -> tuple[float, float]:
    """Env-steps per second (wall, CPU) of BatchedDisasterSim(copy=False) with random actions."""
    sim = BatchedDisasterSim(config.scene, n_envs=n_envs, copy=False)
    sim.reset(seed=config.seed)
    actions = [sim.sample_actions() for _ in range(config.batched_steps)]
    for action in actions[:10]:
        sim.step(action)
    return _rates(lambda: [sim.step(action) for action in actions], n_envs * config.batched_steps)


def bench_copy(config: BenchConfig, obs_shape: tuple[int, ...], n_envs: int) -> float:
    """Observations per second that np.copyto alone can write: (n_envs, *obs_shape) float32 per call."""
    source = np.random.default_rng(config.seed).random((n_envs, *obs_shape), dtype=np.float32)
    target = np.empty_like(source)
    repeats = max(config.copy_repeats // n_envs, 20)
    start = time.perf_counter()
    for _ in range(repeats):
        np.copyto(target, source)
    return n_envs * repeats / (time.perf_counter() - start)


def profile_top(run: Any, limit: int = 12) -> list[dict[str, Any]]:
    """cProfile of ``run()``: the ``limit`` functions with the most own time."""
    profiler = cProfile.Profile()
    profiler.runcall(run)
    stats = pstats.Stats(profiler, stream=io.StringIO())
    total = sum(entry[2] for entry in stats.stats.values())  # type: ignore[attr-defined]
    rows = sorted(stats.stats.items(), key=lambda item: item[1][2], reverse=True)[:limit]  # type: ignore[attr-defined]
    return [{"function": f"{Path(file).name}:{line}({name})", "calls": int(calls), "own_s": round(own, 4),
             "cumulative_s": round(cumulative, 4), "own_share": round(own / total, 3)}
            for (file, line, name), (_, calls, own, cumulative, _) in rows]


def _wall_and_cpu(key: str, rates: Any) -> dict[str, Any]:
    """{key: wall rate(s), key with _cpu: CPU rate(s)} from a (wall, cpu) pair or a dict of pairs."""
    if isinstance(rates, dict):
        return {key: {n: wall for n, (wall, _) in rates.items()},
                f"{key}_cpu": {n: cpu for n, (_, cpu) in rates.items()}}
    return {key: rates[0], f"{key}_cpu": rates[1]}


def run_benchmarks(config: BenchConfig) -> dict[str, Any]:
    """Every figure of the benchmark as a plain dict (the content of results_sim.json)."""
    probe = DisasterSimEnv(config.scene)
    obs_shape = tuple(int(v) for v in probe.observation_space.shape)
    rng = np.random.default_rng(config.seed)
    nvec = probe.action_space.nvec
    profile_actions = rng.integers(0, nvec, size=(config.profile_steps, len(nvec)))
    batched_profile = BatchedDisasterSim(config.scene, n_envs=max(config.batch_sizes), copy=False)
    batched_profile.reset(seed=config.seed)
    profile_batches = max(config.profile_steps // 10, 10)
    batched_profile_actions = [batched_profile.sample_actions() for _ in range(profile_batches)]
    return {
        "config": asdict(config),
        "scene": {"name": config.scene, "n_uvs": probe.scene.n_uvs, "n_pois": probe.scene.n_pois,
                  "obs_shape": list(obs_shape)},
        "machine": {"python": platform.python_version(), "numpy": np.__version__,
                    "processor": platform.machine(), "threads": os.environ["OMP_NUM_THREADS"]},
        **_wall_and_cpu("single_env_steps_per_s", bench_single(config)),
        **_wall_and_cpu("batched_env_steps_per_s", {str(n): bench_batched(config, n) for n in config.batch_sizes}),
        "obs_copy_per_s": {"1": bench_copy(config, obs_shape, 1),
                           **{str(n): bench_copy(config, obs_shape, n) for n in config.batch_sizes}},
        "targets": {"single_env_steps_per_s": TARGET_SINGLE_STEPS_PER_S,
                    "batched_env_steps_per_s": TARGET_BATCHED_ENV_STEPS_PER_S},
        "profile_single": profile_top(lambda: _single_loop(DisasterSimEnv(config.scene), profile_actions)),
        "profile_batched": profile_top(lambda: [batched_profile.step(a) for a in batched_profile_actions]),
    }


def format_report(results: dict[str, Any]) -> str:
    lines = [f"DisasterSim throughput, scene {results['scene']['name']} (U={results['scene']['n_uvs']}, "
             f"P={results['scene']['n_pois']}, obs {tuple(results['scene']['obs_shape'])}), one core",
             f"{'measurement':44s} {'per second':>12s} {'(per CPU s)':>12s} {'target':>10s} {'ratio':>7s}"]

    def row(label: str, value: float, cpu: float | None = None, target: float | None = None) -> None:
        cpu_text = f"({cpu:,.0f})" if cpu is not None else ""
        ratio = f"{value / target:7.2f}" if target else ""
        lines.append(f"{label:44s} {value:12,.0f} {cpu_text:>12s} {target or 0:10,.0f} {ratio}" if target
                     else f"{label:44s} {value:12,.0f}")

    row("DisasterSimEnv steps", results["single_env_steps_per_s"], results["single_env_steps_per_s_cpu"],
        TARGET_SINGLE_STEPS_PER_S)
    for n, value in results["batched_env_steps_per_s"].items():
        row(f"BatchedDisasterSim N={n} env-steps", value, results["batched_env_steps_per_s_cpu"][n],
            TARGET_BATCHED_ENV_STEPS_PER_S)
    for n, value in results["obs_copy_per_s"].items():
        row(f"np.copyto of the obs, N={n} (obs written)", value)
    for key, title in (("profile_single", "cProfile, one env"), ("profile_batched", "cProfile, batched")):
        lines.append(f"\n{title}: functions by own time")
        lines += [f"  {entry['own_share']:6.1%} {entry['own_s']:8.3f} s {entry['calls']:8d} calls  "
                  f"{entry['function']}" for entry in results[key]]
    return "\n".join(lines)


@click.command()
@click.option("--quick", is_flag=True, help="Few steps: a smoke check, not a measurement.")
@click.option("--scene", default=BenchConfig.scene, show_default=True)
@click.option("--out", "out_path", type=click.Path(dir_okay=False, path_type=Path), default=DEFAULT_RESULTS,
              show_default=True, help="Where to write the figures as JSON.")
def main(quick: bool, scene: str, out_path: Path) -> None:
    config = BenchConfig(scene=scene, single_steps=200, batched_steps=20, copy_repeats=200,
                         profile_steps=100) if quick else BenchConfig(scene=scene)
    results = run_benchmarks(config)
    click.echo(format_report(results))
    out_path.write_text(json.dumps(results, indent=1) + "\n")
    click.echo(f"\nwrote {out_path}")


if __name__ == "__main__":
    main()
