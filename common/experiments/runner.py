"""Run an experiment's plan: train each learned algorithm (SerialTrainer), evaluate every run with the
section 6.2 protocol (``evaluate``), read the learning curves back from TensorBoard, and write
``results.json``, ``report.md`` and the PNG plots into the output folder.

Runs go one after another, or ``jobs`` at a time in worker processes (each with its share of the
CPU threads). Progress lines say which run of how many is going and an ETA weighted by each run's
expected cost.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import shutil
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from datetime import UTC, datetime
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
import torch

from disastervc.common.evaluation import METRIC_NAMES, evaluate, make_policy_factory
from disastervc.common.experiments.plans import PLANS, SWEEP_VARIABLES, RunSpec
from disastervc.common.experiments.presets import EXPERIMENTS, CityShape, Preset
from disastervc.common.training.config import TrainConfig
from disastervc.common.training.learned_policies import register_learned_policies
from disastervc.common.training.serial import SerialTrainer

CURVE_METRICS = ("xi", "zeta")
"""Learning curves kept per learned run: the trainer's ``episode/<metric>`` scalars against env steps."""
_SECONDS_PER_STEP = {"impact": 1 / 930, "ca2c": 1 / 1650, "impala": 1 / 1800}
_DRL_SECONDS_PER_STEP = {(True, True): 1 / 100, (False, True): 1 / 400, (True, False): 1 / 570,
                         (False, False): 1 / 900}
"""Measured serial-trainer cost on city-earthquake (2 idle cores; drl-disastervc keyed by (use_pc,
use_mhra)), used only to weight the ETA."""


@dataclass
class RunResult:
    """One (setting, algorithm): the evaluation's summaries, training counters and curves."""

    spec: RunSpec
    metrics: dict[str, dict[str, float]]
    """metric -> {"mean", "std"} over the evaluation episodes (METRIC_NAMES)."""
    episodes: int
    train: dict[str, Any] | None
    """env_steps, updates, episodes, wall_s of the training run; None for planners."""
    curves: dict[str, list[list[float]]]
    """metric -> [[env_steps, value], ...] from the run's TensorBoard files (empty for planners)."""
    eval_wall_s: float

    def to_json_dict(self) -> dict[str, Any]:
        return {"spec": dataclasses.asdict(self.spec), "metrics": self.metrics, "episodes": self.episodes,
                "train": self.train, "curves": self.curves, "eval_wall_s": self.eval_wall_s}


@dataclass
class ExperimentResult:
    """Everything the report and the plots are made from (also ``results.json``)."""

    experiment: str
    preset: Preset
    command: str
    machine: dict[str, Any]
    started_utc: str
    wall_s: float
    runs: list[RunResult]

    @property
    def sweep_variable(self) -> str | None:
        return SWEEP_VARIABLES.get(self.experiment)

    def to_json_dict(self) -> dict[str, Any]:
        return {"experiment": self.experiment, "preset": self.preset.to_dict(), "command": self.command,
                "machine": self.machine, "started_utc": self.started_utc, "wall_s": self.wall_s,
                "sweep_variable": self.sweep_variable, "runs": [run.to_json_dict() for run in self.runs]}


def preset_from_dict(values: dict[str, Any]) -> Preset:
    """Inverse of :meth:`Preset.to_dict` (JSON lists back to tuples)."""
    fields = dict(values)
    fields["city"] = CityShape(**{**fields["city"], "workzone_m": tuple(fields["city"]["workzone_m"])})
    for name in ("poi_grid", "uv_grid", "snr_grid_db", "heads_grid", "bk_grid"):
        fields[name] = tuple(fields[name])
    fields["algo_overrides"] = tuple((k, tuple(v) if isinstance(v, list) else v)
                                     for k, v in fields["algo_overrides"].items())
    return Preset(**fields)


def _spec_from_dict(values: dict[str, Any]) -> RunSpec:
    overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in values["algo_overrides"].items()}
    return RunSpec(**{**values, "algo_overrides": overrides})


def load_results(path: Path) -> ExperimentResult:
    """An ``results.json`` back as the ExperimentResult it was written from (to redraw plots or report)."""
    data = json.loads(Path(path).read_text())
    runs = [RunResult(spec=_spec_from_dict(run["spec"]), metrics=run["metrics"], episodes=run["episodes"],
                      train=run["train"], curves=run["curves"], eval_wall_s=run["eval_wall_s"])
            for run in data["runs"]]
    return ExperimentResult(experiment=data["experiment"], preset=preset_from_dict(data["preset"]),
                            command=data["command"], machine=data["machine"], started_utc=data["started_utc"],
                            wall_s=data["wall_s"], runs=runs)


def machine_info(device: str) -> dict[str, Any]:
    info: dict[str, Any] = {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                            "python": platform.python_version(), "torch": torch.__version__,
                            "numpy": np.__version__, "device": device, "torch_threads": torch.get_num_threads()}
    if device.startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return info


def read_curves(tb_folder: Path) -> dict[str, list[list[float]]]:
    """``episode/<metric>`` scalars of the trainer's event files, sorted by env steps."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    if not tb_folder.is_dir():
        return {}
    accumulator = EventAccumulator(str(tb_folder), size_guidance={"scalars": 0})
    accumulator.Reload()
    tags = set(accumulator.Tags().get("scalars", []))
    curves = {}
    for metric in CURVE_METRICS:
        tag = f"episode/{metric}"
        if tag in tags:
            curves[metric] = sorted([float(e.step), float(e.value)] for e in accumulator.Scalars(tag))
    return curves


def _train(spec: RunSpec, preset: Preset, device: str, seed: int, show_progress: bool) -> dict[str, Any]:
    run_dir = Path(spec.run_dir)
    if (run_dir / "config.json").is_file():
        # a previous run in the same folder: its checkpoints and event files would mix into this one
        shutil.rmtree(run_dir)
    config = TrainConfig(algo=spec.algo, scene=spec.scene, total_env_steps=preset.env_steps, run_dir=str(run_dir),
                         seed=seed, device=device, actors=preset.actors, eval_episodes=0,
                         checkpoint_every_updates=preset.checkpoint_every_updates,
                         algo_overrides=dict(spec.algo_overrides), sim_params=dict(spec.sim_params))
    summary = SerialTrainer(config, show_progress=show_progress).run()
    return {"env_steps": summary.env_steps, "updates": summary.updates, "episodes": summary.episodes,
            "wall_s": summary.wall_s, "training_episodes": summary.training_episodes}


def execute_run(spec: RunSpec, preset: Preset, device: str = "cpu", seed: int = 0,
                show_progress: bool = False) -> RunResult:
    """Train (learned algorithms) then evaluate ``preset.eval_episodes`` episodes from seed ``seed``."""
    train = None
    curves: dict[str, list[list[float]]] = {}
    if spec.learned:
        register_learned_policies()
        train = _train(spec, preset, device, seed, show_progress)
        curves = read_curves(Path(spec.run_dir) / "tb")
        factory = make_policy_factory(spec.algo, checkpoint=Path(spec.run_dir) / "checkpoints" / "latest.pth",
                                      device=device)
    else:
        factory = make_policy_factory(spec.algo)
    started = time.perf_counter()
    result = evaluate(factory, spec.scene, episodes=preset.eval_episodes, seed=seed, params=spec.sim_params,
                      progress=False, algo=spec.algo)
    metrics = {name: {"mean": result.summary(name).mean, "std": result.summary(name).std} for name in METRIC_NAMES}
    return RunResult(spec=spec, metrics=metrics, episodes=len(result.episodes), train=train, curves=curves,
                     eval_wall_s=time.perf_counter() - started)


def estimated_cost_s(spec: RunSpec, preset: Preset) -> float:
    """Rough seconds for a run, to weight the ETA (ratios matter, not the scale)."""
    eval_s = preset.eval_episodes * (preset.T or 400) * 0.002
    if not spec.learned:
        return eval_s
    if spec.algo == "drl-disastervc":
        key = (bool(spec.algo_overrides.get("use_pc", True)), bool(spec.algo_overrides.get("use_mhra", True)))
        per_step = _DRL_SECONDS_PER_STEP[key]
    else:
        per_step = _SECONDS_PER_STEP[spec.algo]
    return 2.0 + preset.env_steps * per_step + 4 * eval_s  # 2 s: building envs and models


class ProgressLog:
    """``[i/n] what ... done in Xs | elapsed | ETA`` lines; the ETA scales elapsed time by expected cost."""

    def __init__(self, specs: list[RunSpec], preset: Preset, log: Callable[[str], None]) -> None:
        self.costs = [estimated_cost_s(spec, preset) for spec in specs]
        self.done_cost = 0.0
        self.done = 0
        self.started = time.perf_counter()
        self.log = log

    def starting(self, index: int, spec: RunSpec, queued: bool = False) -> None:
        """``queued``: handed to a worker pool, which starts it when a worker is free."""
        what = "training + evaluating" if spec.learned else "evaluating"
        self.log(f"[{index + 1}/{len(self.costs)}] {'queued: ' if queued else ''}{what} {spec.describe()}")

    def finished(self, index: int, result: RunResult, run_s: float) -> None:
        self.done += 1
        self.done_cost += self.costs[index]
        elapsed = time.perf_counter() - self.started
        remaining = sum(self.costs) - self.done_cost
        eta = elapsed * remaining / self.done_cost if self.done_cost > 0 else float("nan")
        xi = result.metrics["xi"]
        self.log(f"[{self.done}/{len(self.costs)}] done {result.spec.describe()} in {run_s:.1f} s: "
                 f"xi {xi['mean']:.4g} ± {xi['std']:.2g} | elapsed {_clock(elapsed)} | ETA {_clock(eta)}")


def _clock(seconds: float) -> str:
    if not np.isfinite(seconds):
        return "?"
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


def _worker_init(threads: int) -> None:
    torch.set_num_threads(threads)


def _timed_run(spec: RunSpec, preset: Preset, device: str, seed: int, show_progress: bool
               ) -> tuple[RunResult, float]:
    started = time.perf_counter()
    result = execute_run(spec, preset, device, seed, show_progress)
    return result, time.perf_counter() - started


def execute_plan(specs: list[RunSpec], preset: Preset, device: str = "cpu", seed: int = 0, jobs: int = 1,
                 log: Callable[[str], None] | None = None, show_progress: bool | None = None) -> list[RunResult]:
    """Every run of ``specs``, in order (``jobs`` > 1: in that many spawned worker processes)."""
    log = log or (lambda line: print(line, file=sys.stderr, flush=True))
    progress = ProgressLog(specs, preset, log)
    bars = preset.show_train_progress if show_progress is None else show_progress
    results: list[RunResult | None] = [None] * len(specs)
    if jobs <= 1:
        for index, spec in enumerate(specs):
            progress.starting(index, spec)
            result, run_s = _timed_run(spec, preset, device, seed, bars)
            results[index] = result
            progress.finished(index, result, run_s)
    else:
        threads = max(1, (os.cpu_count() or 1) // jobs)
        with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn"), initializer=_worker_init,
                                 initargs=(threads,)) as pool:
            futures = {}
            for index, spec in enumerate(specs):
                progress.starting(index, spec, queued=True)
                # parallel trainers would draw interleaved bars: the run lines are the progress
                futures[pool.submit(_timed_run, spec, preset, device, seed, False)] = index
            for future in as_completed(futures):
                index = futures[future]
                result, run_s = future.result()
                results[index] = result
                progress.finished(index, result, run_s)
    return [result for result in results if result is not None]


def run_experiment(experiment: str, preset: Preset, out: Path, device: str = "cpu", seed: int = 0,
                   jobs: int = 1, command: str = "", log: Callable[[str], None] | None = None,
                   show_progress: bool | None = None) -> ExperimentResult:
    """Plan, run, and write ``out/results.json``, ``out/report.md`` and the plots."""
    from disastervc.common.experiments.plots import write_plots
    from disastervc.common.experiments.report import write_report

    if experiment not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {experiment!r}; known: {', '.join(EXPERIMENTS)}")
    out.mkdir(parents=True, exist_ok=True)
    started_utc = datetime.now(UTC).isoformat(timespec="seconds")
    started = time.perf_counter()
    specs = PLANS[experiment](preset, out)
    runs = execute_plan(specs, preset, device=device, seed=seed, jobs=jobs, log=log, show_progress=show_progress)
    result = ExperimentResult(experiment=experiment, preset=preset, command=command, machine=machine_info(device),
                              started_utc=started_utc, wall_s=time.perf_counter() - started, runs=runs)
    (out / "results.json").write_text(json.dumps(result.to_json_dict(), indent=1, allow_nan=False) + "\n")
    plots = write_plots(result, out)
    write_report(result, out / "report.md", plots)
    return result


def rewrite_report(out: Path, experiment: str) -> ExperimentResult:
    """Render ``out/report.md`` and the plots again from ``out/results.json`` (nothing is trained);
    a ValueError, before anything is written, if that file holds another experiment."""
    from disastervc.common.experiments.plots import write_plots
    from disastervc.common.experiments.report import write_report

    path = out / "results.json"
    if not path.exists():
        raise FileNotFoundError(f"no {path}: run the experiment first")
    result = load_results(path)
    if result.experiment != experiment:
        raise ValueError(f"it holds the {result.experiment!r} experiment, not {experiment!r}")
    write_report(result, out / "report.md", write_plots(result, out))
    return result
