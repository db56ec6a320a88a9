"""Simulator throughput: one DisasterSimEnv on one core, BatchedDisasterSim on one core and on two
(two processes, each stepping its own batch at the same time), and the floor: a compiled loop doing only
the per-env arithmetic of a step. Prints a table beside the targets, a cProfile of the hottest
functions, and writes the figures to bench/results_sim.json.

Each rate is the median of ``repeats`` runs; per wall-clock second and, in brackets, per second of
the process's CPU time: on a machine shared with other jobs the wall-clock figure drops while the CPU
figure stays closer to what an idle core gives. The 1-minute load average before and after is recorded.

The floor (:func:`floor_kernel`) moves every UV, charges its energy, measures its squared distance to
every PoI, evaluates eqs 2-3 on ``n_serviced`` links and eq 6 over the PoIs, for N envs in one call:
the ~10 kFLOP of a step with no obstacle test, no choice of the nearest PoIs, no observation and no
Python. What the simulator adds above it is those and the cost of a call.

    .venv/bin/python bench/bench_sim.py            # full run, about 40 s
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
import multiprocessing  # noqa: E402
import platform  # noqa: E402
import pstats  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import click  # noqa: E402
import numpy as np  # noqa: E402
from numba import njit  # noqa: E402

from disastervc.common.sim import BatchedDisasterSim, DisasterSimEnv, physics  # noqa: E402

TARGET_SINGLE_STEPS_PER_S = 10_000.0
TARGET_BATCHED_ENV_STEPS_PER_S = 100_000.0
"""Batched env steps per second on two cores (issue 17)."""
TWO_CORE_BATCH = 64
DEFAULT_RESULTS = Path(__file__).with_name("results_sim.json")


@dataclass(frozen=True)
class BenchConfig:
    """What to measure. The defaults are the paper's setting (U = 2, P = 250, the 1000 m city)."""

    scene: str = "city-earthquake"
    single_steps: int = 3000
    """Steps of the one-env loop (autoreset with env.reset when an episode ends)."""
    batched_steps: int = 400
    """Batched steps per batch size (so N * batched_steps env-steps; 400 = one whole episode, T)."""
    batch_sizes: tuple[int, ...] = (10, 32, 64)
    two_core_steps: int = 2000
    """Batched steps of each of the two processes stepping N = 64 together."""
    floor_envs: int = 64
    floor_calls: int = 200
    repeats: int = 5
    """Runs of each measurement; the table shows their median."""
    copy_repeats: int = 2000
    profile_steps: int = 1500
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("single_steps", "batched_steps", "two_core_steps", "floor_envs", "floor_calls", "repeats",
                     "copy_repeats", "profile_steps"):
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


def _median_rates(run: Any, count: int, repeats: int) -> tuple[float, float]:
    """Medians (wall, CPU) of :func:`_rates` over ``repeats`` runs."""
    runs = [_rates(run, count) for _ in range(repeats)]
    return statistics.median(wall for wall, _ in runs), statistics.median(cpu for _, cpu in runs)


def bench_single(config: BenchConfig) -> tuple[float, float]:
    """Steps per second (wall, CPU) of one raw DisasterSimEnv (no gym.make wrappers), random actions,
    obs and info included."""
    env = DisasterSimEnv(config.scene)
    rng = np.random.default_rng(config.seed)
    actions = rng.integers(0, env.action_space.nvec, size=(config.single_steps, len(env.action_space.nvec)))
    _single_loop(env, actions[: min(100, len(actions))])  # warm caches and lazy imports
    return _median_rates(lambda: _single_loop(env, actions), config.single_steps, config.repeats)


def _batched_run(config: BenchConfig, n_envs: int, steps: int) -> tuple[Any, int]:
    """A run of ``steps`` random batched steps of BatchedDisasterSim(copy=False) (autoreset included),
    warmed up, and the env steps it makes."""
    sim = BatchedDisasterSim(config.scene, n_envs=n_envs, copy=False)
    sim.reset(seed=config.seed)
    actions = [sim.sample_actions() for _ in range(steps)]
    for action in actions[:10]:
        sim.step(action)
    return (lambda: [sim.step(action) for action in actions]), n_envs * steps


def bench_batched(config: BenchConfig, n_envs: int) -> tuple[float, float]:
    """Env-steps per second (wall, CPU) of BatchedDisasterSim(copy=False) with random actions, one core."""
    run, count = _batched_run(config, n_envs, config.batched_steps)
    return _median_rates(run, count, config.repeats)


def _two_core_worker(config: BenchConfig, start: Any, results: Any) -> None:
    run, count = _batched_run(config, TWO_CORE_BATCH, config.two_core_steps)
    start.wait()
    results.put(_rates(run, count))


def bench_two_cores(config: BenchConfig) -> dict[str, float]:
    """Env steps per second of two processes, each stepping its own BatchedDisasterSim(N = 64) from a
    common start: the sum of their rates (wall and CPU), the median over ``repeats`` rounds."""
    context = multiprocessing.get_context("spawn")  # a fresh interpreter, as an actor process is
    rounds = []
    for _ in range(config.repeats):
        start, results = context.Barrier(2), context.Queue()
        workers = [context.Process(target=_two_core_worker, args=(config, start, results)) for _ in range(2)]
        for worker in workers:
            worker.start()
        rates = [results.get(timeout=600) for _ in workers]
        for worker in workers:
            worker.join()
        rounds.append((sum(wall for wall, _ in rates), sum(cpu for _, cpu in rates)))
    return {"wall": statistics.median(wall for wall, _ in rounds), "cpu": statistics.median(cpu for _, cpu in rounds),
            "wall_rounds": [wall for wall, _ in rounds]}


@njit(cache=True)
def floor_kernel(uv_position_m, displacement_m, move, poi_position_m, poi_data_mbit, remaining_mbit, collected_mbit,
                 energy_kj, channel, radius_m2, n_serviced, tau_s):
    """The per-env arithmetic of one slot for N envs (module docstring); returns the sum of the
    rewards so that nothing is optimised away."""
    freq_hz, psi_los_db, psi_nlos_db, alpha1, alpha2, ptx_dbm, noise_dbm, bandwidth_hz, snr0_db = channel
    total = 0.0
    n_envs, n_uvs = move.shape
    for env in range(n_envs):
        for uv in range(n_uvs):
            for axis in range(3):
                uv_position_m[env, uv, axis] += displacement_m[move[env, uv], axis]
            energy_kj[env, uv] -= 0.025 * tau_s
            in_range = 0
            for poi in range(poi_position_m.shape[0]):
                dx = poi_position_m[poi, 0] - uv_position_m[env, uv, 0]
                dy = poi_position_m[poi, 1] - uv_position_m[env, uv, 1]
                dz = poi_position_m[poi, 2] - uv_position_m[env, uv, 2]
                if dx * dx + dy * dy + dz * dz <= radius_m2:
                    in_range += 1
            for poi in range(n_serviced):  # eqs 2-3 on n_serviced links
                dx = uv_position_m[env, uv, 0] - poi_position_m[poi, 0]
                dy = uv_position_m[env, uv, 1] - poi_position_m[poi, 1]
                dz = uv_position_m[env, uv, 2] - poi_position_m[poi, 2]
                horizontal = np.hypot(dx, dy)
                elevation = np.arctan2(np.abs(dz), horizontal) * (180.0 / np.pi)
                distance = max(np.sqrt(horizontal * horizontal + dz * dz), 1.0)
                loss = 20.0 * np.log10(4.0 * np.pi * freq_hz * distance / 299_792_458.0) + psi_nlos_db + (
                    psi_los_db - psi_nlos_db) / (1.0 + alpha1 * np.exp(-alpha2 * elevation))
                snr = ptx_dbm - loss - noise_dbm
                got = min(remaining_mbit[env, poi], bandwidth_hz * np.log2(1.0 + 10.0 ** (snr / 10.0)) / 1e6
                          * tau_s / (n_serviced + in_range)) if snr >= snr0_db else 0.0
                remaining_mbit[env, poi] -= got
                collected_mbit[env, poi] += got
            for axis in range(3):  # back, so that repeated calls stay in the workzone
                uv_position_m[env, uv, axis] -= displacement_m[move[env, uv], axis]
        squares, fractions = 0.0, 0.0  # eq 6
        for poi in range(poi_position_m.shape[0]):
            fraction = collected_mbit[env, poi] / poi_data_mbit[poi]
            fractions += fraction
            squares += fraction * fraction
        total += fractions * fractions / (poi_position_m.shape[0] * squares) if squares > 0.0 else 0.0
    return total


def bench_floor(config: BenchConfig) -> tuple[float, float]:
    """Env steps per second (wall, CPU) of :func:`floor_kernel` over ``floor_envs`` envs per call."""
    sim = BatchedDisasterSim(config.scene, n_envs=config.floor_envs)
    core = sim.core
    moves = np.random.default_rng(config.seed).integers(0, len(core.move_length_m),
                                                        size=(config.floor_envs, core.n_uvs))
    p = sim.params
    radius_m2 = p.resolved_service_radius_m ** 2
    arguments = (core.uv_position_m.copy(), core.move_displacement_m, moves,
                 np.ascontiguousarray(sim.scene.poi_position_m), sim.scene.poi_data_mbit,
                 core.poi_remaining_mbit.copy(), core.poi_collected_mbit.copy(), core.uv_energy_kj.copy(),
                 physics.channel_constants(p), radius_m2, min(p.n_serviced, core.n_pois), p.tau_s)
    floor_kernel(*arguments)  # compile or load

    def run() -> None:
        for _ in range(config.floor_calls):
            floor_kernel(*arguments)

    return _median_rates(run, config.floor_envs * config.floor_calls, config.repeats)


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
    load_before = os.getloadavg()[0]
    two_cores = bench_two_cores(config)
    results = {
        "config": asdict(config),
        "scene": {"name": config.scene, "n_uvs": probe.scene.n_uvs, "n_pois": probe.scene.n_pois,
                  "obs_shape": list(obs_shape)},
        "machine": {"python": platform.python_version(), "numpy": np.__version__,
                    "processor": platform.machine(), "threads": os.environ["OMP_NUM_THREADS"],
                    "cpus": os.cpu_count(), "load_average_1min_before": load_before},
        **_wall_and_cpu("single_env_steps_per_s", bench_single(config)),
        **_wall_and_cpu("batched_env_steps_per_s", {str(n): bench_batched(config, n) for n in config.batch_sizes}),
        "two_core_batch": TWO_CORE_BATCH,
        "two_core_env_steps_per_s": two_cores["wall"], "two_core_env_steps_per_s_cpu": two_cores["cpu"],
        "two_core_env_steps_per_s_rounds": two_cores["wall_rounds"],
        **_wall_and_cpu("floor_env_steps_per_s", bench_floor(config)),
        "obs_copy_per_s": {"1": bench_copy(config, obs_shape, 1),
                           **{str(n): bench_copy(config, obs_shape, n) for n in config.batch_sizes}},
        "targets": {"single_env_steps_per_s": TARGET_SINGLE_STEPS_PER_S,
                    "batched_env_steps_per_s": TARGET_BATCHED_ENV_STEPS_PER_S},
        "profile_single": profile_top(lambda: _single_loop(DisasterSimEnv(config.scene), profile_actions)),
        "profile_batched": profile_top(lambda: [batched_profile.step(a) for a in batched_profile_actions]),
    }
    results["machine"]["load_average_1min_after"] = os.getloadavg()[0]
    return results


def format_report(results: dict[str, Any]) -> str:
    machine = results["machine"]
    lines = [f"DisasterSim throughput, scene {results['scene']['name']} (U={results['scene']['n_uvs']}, "
             f"P={results['scene']['n_pois']}, obs {tuple(results['scene']['obs_shape'])}), one core unless said; "
             f"median of {results['config']['repeats']} runs; 1-minute load {machine['load_average_1min_before']:.1f} "
             f"before, {machine['load_average_1min_after']:.1f} after, {machine['cpus']} CPUs",
             f"{'measurement':44s} {'per second':>12s} {'(per CPU s)':>12s} {'target':>10s} {'ratio':>7s}"]

    def row(label: str, value: float, cpu: float | None = None, target: float | None = None) -> None:
        cpu_text = f"({cpu:,.0f})" if cpu is not None else ""
        ratio = f"{value / target:7.2f}" if target else ""
        lines.append(f"{label:44s} {value:12,.0f} {cpu_text:>12s} {target or 0:10,.0f} {ratio}" if target
                     else f"{label:44s} {value:12,.0f}")

    row("DisasterSimEnv steps", results["single_env_steps_per_s"], results["single_env_steps_per_s_cpu"],
        TARGET_SINGLE_STEPS_PER_S)
    for n, value in results["batched_env_steps_per_s"].items():
        row(f"BatchedDisasterSim N={n} env-steps", value, results["batched_env_steps_per_s_cpu"][n])
    row(f"2 processes x BatchedDisasterSim N={results['two_core_batch']}, 2 cores", results["two_core_env_steps_per_s"],
        results["two_core_env_steps_per_s_cpu"], TARGET_BATCHED_ENV_STEPS_PER_S)
    row("floor: compiled per-env arithmetic, env-steps", results["floor_env_steps_per_s"],
        results["floor_env_steps_per_s_cpu"])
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
    config = BenchConfig(scene=scene, single_steps=200, batched_steps=20, two_core_steps=100, floor_calls=20,
                         repeats=2, copy_repeats=200, profile_steps=100) if quick else BenchConfig(scene=scene)
    results = run_benchmarks(config)
    click.echo(format_report(results))
    out_path.write_text(json.dumps(results, indent=1) + "\n")
    click.echo(f"\nwrote {out_path}")


if __name__ == "__main__":
    main()
