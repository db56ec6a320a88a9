"""Run an experiment's plan: train each learned row once per seed (SerialTrainer), evaluate every trained
policy with the section 6.2 protocol (``evaluate``) with sampled and with greedy actions and every planner
once, read the learning curves back from TensorBoard, and write ``results.json`` (with intervals and the
claims' verdicts), ``report.md`` and the PNG plots into the output folder.

Runs go one after another, or ``jobs`` at a time in worker processes (each with its share of the
CPU threads). Progress lines say which run of how many is going and an ETA weighted by each run's
expected cost (:mod:`.budget`); a training run shows its bar, or with ``jobs`` > 1 its own labelled
line every ``LINE_EVERY_S`` (env steps, steps/s, ETA, the latest metrics). Each finished run is kept
in ``partial-results.json`` until the end, so ``resume`` can go on after an interruption. An
interruption (Ctrl-C, or SIGTERM, which ``dvc-experiment`` turns into one) cancels the queued runs and
ends the workers' runs in flight, so the command stops within seconds.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import platform
import shutil
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from datetime import UTC, datetime
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
import torch

from disastervc.common.evaluation import METRIC_NAMES, evaluate, make_policy_factory
from disastervc.common.experiments.budget import run_cost_s
from disastervc.common.experiments.plans import PLANS, RunSpec, expand_seeds
from disastervc.common.experiments.presets import EXPERIMENTS, PLANNER_MODE, Preset
from disastervc.common.experiments.results import (
    PARTIAL_NAME,
    Evaluation,
    ExperimentResult,
    ExperimentRun,
    PartialResults,
    ResultsSchemaError,
    load_results,
    preset_from_dict,
)
from disastervc.common.experiments.trajectories import draw_trajectories
from disastervc.common.training.config import TrainConfig
from disastervc.common.training.learned_policies import register_learned_policies
from disastervc.common.training.progress import ProgressLines
from disastervc.common.training.serial import SerialTrainer

LINE_EVERY_S = 300.0
"""With ``jobs`` > 1, each training run prints its progress line this often (a bar per run would clash)."""
WORKER_STOP_S = 10.0
"""With ``jobs`` > 1, how long an interrupted plan's workers get to end after SIGTERM before SIGKILL."""

CURVE_METRICS = ("xi", "zeta")
"""Learning curves kept per learned run: the trainer's ``episode/<metric>`` scalars against env steps."""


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


def _train(spec: RunSpec, preset: Preset, device: str, seed: int, show_progress: bool | ProgressLines
           ) -> dict[str, Any]:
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


def _evaluate(spec: RunSpec, preset: Preset, mode: str, seed: int, device: str) -> Evaluation:
    if spec.learned:
        factory = make_policy_factory(spec.algo, checkpoint=Path(spec.run_dir) / "checkpoints" / "latest.pth",
                                      device=device, options={"greedy": mode == "greedy"})
    else:
        factory = make_policy_factory(spec.algo)
    started = time.perf_counter()
    result = evaluate(factory, spec.scene, episodes=preset.eval_episodes, seed=seed, params=spec.sim_params,
                      progress=False, algo=spec.algo)
    episodes = {name: [float(getattr(episode, name)) for episode in result.episodes] for name in METRIC_NAMES}
    return Evaluation(mode=mode, episodes=episodes, wall_s=time.perf_counter() - started)


def execute_run(spec: RunSpec, preset: Preset, device: str = "cpu", seed: int = 0,
                show_progress: bool | ProgressLines = False) -> ExperimentRun:
    """Train a learned spec (at ``spec.seed``, else ``seed``) and evaluate it in every mode of
    ``preset.eval_modes``, or evaluate a planner once; every evaluation runs episodes ``seed`` ...
    ``seed + eval_episodes - 1``, so all policies face the same episodes."""
    train = None
    curves: dict[str, list[list[float]]] = {}
    if not spec.learned:
        return ExperimentRun(spec=spec, evaluations={PLANNER_MODE: _evaluate(spec, preset, PLANNER_MODE, seed, device)},
                         train=None, curves={})
    register_learned_policies()
    train = _train(spec, preset, device, seed if spec.seed is None else spec.seed, show_progress)
    curves = read_curves(Path(spec.run_dir) / "tb")
    evaluations = {mode: _evaluate(spec, preset, mode, seed, device) for mode in preset.eval_modes}
    return ExperimentRun(spec=spec, evaluations=evaluations, train=train, curves=curves)


def estimated_cost_s(spec: RunSpec, preset: Preset) -> float:
    """Rough seconds for one run (one seed), to weight the ETA (see :mod:`.budget`)."""
    return run_cost_s(spec, preset)


class ProgressLog:
    """``[i/n] what ... done in Xs | elapsed | ETA`` lines (i counts finished runs). The ETA scales the
    expected cost still to run (:mod:`.budget`) by how the finished runs' times compared with theirs; with
    ``jobs`` workers it divides by ``jobs`` and takes off the time the workers have already put into the
    runs in flight (the workers' time not spent on finished runs)."""

    def __init__(self, specs: list[RunSpec], preset: Preset, log: Callable[[str], None], jobs: int = 1) -> None:
        self.costs = [estimated_cost_s(spec, preset) for spec in specs]
        self.jobs = max(1, jobs)
        self.done_cost = 0.0
        self.done_s = 0.0
        self.done = 0
        self.started = time.perf_counter()
        self.log = log

    def starting(self, index: int, spec: RunSpec, queued: bool = False) -> None:
        """``queued``: handed to a worker pool, which starts it when a worker is free."""
        what = "training + evaluating" if spec.learned else "evaluating"
        self.log(f"[{index + 1}/{len(self.costs)}] {'queued: ' if queued else ''}{what} {spec.describe()}")

    def finished(self, index: int, result: ExperimentRun, run_s: float) -> None:
        self.done += 1
        self.done_cost += self.costs[index]
        self.done_s += run_s
        elapsed = time.perf_counter() - self.started
        eta = self.eta_s(elapsed)
        xi = result.metrics["xi"]
        self.log(f"[{self.done}/{len(self.costs)}] done {result.spec.describe()} in {run_s:.1f} s: "
                 f"xi {xi['mean']:.4g} ± {xi['std']:.2g} | elapsed {_clock(elapsed)} | ETA {_clock(eta)}")

    def eta_s(self, elapsed: float) -> float:
        """Seconds still to go, ``elapsed`` seconds in (NaN before anything with a cost has finished)."""
        if self.done_cost <= 0:
            return float("nan")
        remaining = sum(self.costs) - self.done_cost
        if remaining <= 0:
            return 0.0
        work_s = remaining * self.done_s / self.done_cost  # worker-seconds, at the pace seen so far
        in_flight_s = max(self.jobs * elapsed - self.done_s, 0.0)  # the workers' time not in finished runs
        return max(work_s - in_flight_s, 0.0) / self.jobs


def _clock(seconds: float) -> str:
    if not np.isfinite(seconds):
        return "?"
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


def _worker_init(threads: int) -> None:
    torch.set_num_threads(threads)


def _timed_run(spec: RunSpec, preset: Preset, device: str, seed: int, show_progress: bool | ProgressLines
               ) -> tuple[ExperimentRun, float]:
    started = time.perf_counter()
    result = execute_run(spec, preset, device, seed, show_progress)
    return result, time.perf_counter() - started


def _stderr_line(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def execute_plan(specs: list[RunSpec], preset: Preset, device: str = "cpu", seed: int = 0, jobs: int = 1,
                 log: Callable[[str], None] | None = None, show_progress: bool | None = None,
                 on_result: Callable[[ExperimentRun], None] | None = None) -> list[ExperimentRun]:
    """Every run of ``specs``, in order (``jobs`` > 1: in that many spawned worker processes);
    ``on_result`` is called with each run as it finishes (in this process)."""
    log = log or _stderr_line
    progress = ProgressLog(specs, preset, log, jobs)
    bars = preset.show_train_progress if show_progress is None else show_progress
    results: list[ExperimentRun | None] = [None] * len(specs)
    if jobs <= 1:
        for index, spec in enumerate(specs):
            progress.starting(index, spec)
            result, run_s = _timed_run(spec, preset, device, seed, bars)
            results[index] = result
            progress.finished(index, result, run_s)
            if on_result is not None:
                on_result(result)
    else:
        threads = max(1, (os.cpu_count() or 1) // jobs)
        pool = ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn"), initializer=_worker_init,
                                   initargs=(threads,))
        try:
            futures = {}
            for index, spec in enumerate(specs):
                progress.starting(index, spec, queued=True)
                # parallel trainers' bars would overwrite each other: each prints a labelled line instead
                lines = ProgressLines(f"[{index + 1}/{len(specs)}] {spec.describe()}", LINE_EVERY_S) if bars else False
                futures[pool.submit(_timed_run, spec, preset, device, seed, lines)] = index
            for future in as_completed(futures):
                index = futures[future]
                result, run_s = future.result()
                results[index] = result
                progress.finished(index, result, run_s)
                if on_result is not None:
                    on_result(result)
        except BaseException:
            # Ctrl-C, or SIGTERM turned into KeyboardInterrupt, reaches only this process: leaving the pool
            # normally would wait for the runs in flight and then start the queued ones
            _stop_workers(pool)
            raise
        pool.shutdown()
    return [result for result in results if result is not None]


def _stop_workers(pool: ProcessPoolExecutor, timeout_s: float = WORKER_STOP_S) -> None:
    """Cancel the queued runs and end the workers' runs in flight: SIGTERM to each worker process, then
    SIGKILL to one still alive after ``timeout_s``."""
    pool.shutdown(wait=False, cancel_futures=True)
    workers = multiprocessing.active_children()
    for worker in workers:
        worker.terminate()
    deadline = time.monotonic() + timeout_s
    for worker in workers:
        worker.join(max(deadline - time.monotonic(), 0.0))
        if worker.is_alive():
            worker.kill()
            worker.join(timeout_s)


def describe_plan(experiment: str, preset: Preset, seed: int = 0) -> list[str]:
    """What ``run_experiment`` would run, one line per run with its estimated cost, then the budget
    statement; trains nothing (the sweeps' generated scenes go to a temporary folder)."""
    import tempfile

    from disastervc.common.experiments.budget import estimate

    preset = preset.for_experiment(experiment)
    with tempfile.TemporaryDirectory(prefix="dvc-plan-") as folder:
        plan = PLANS[experiment](preset, Path(folder))
    specs = expand_seeds(plan, preset.seeds, first_seed=seed)
    lines = [f"[{index + 1}/{len(specs)}] {'train + evaluate' if spec.learned else 'evaluate'} {spec.describe()}: "
             f"~{_clock(run_cost_s(spec, preset))}" for index, spec in enumerate(specs)]
    lines.append(f"budget: {estimate(plan, preset).statement(preset)}")
    if preset.budget_note:
        lines.append(f"why: {preset.budget_note}")
    return lines


def write_results(result: ExperimentResult, out: Path) -> None:
    """``out/results.json`` (with every row's intervals and the claims' verdicts), the plots, the report."""
    from disastervc.common.experiments.claims import check_claims
    from disastervc.common.experiments.plots import write_plots
    from disastervc.common.experiments.report import write_report

    document = {**result.to_json_dict(), "claims": [claim.to_json_dict() for claim in check_claims(result)]}
    (out / "results.json").write_text(json.dumps(document, indent=1, allow_nan=False) + "\n")
    write_report(result, out / "report.md", write_plots(result, out))


def run_experiment(experiment: str, preset: Preset, out: Path, device: str = "cpu", seed: int = 0,
                   jobs: int = 1, command: str = "", log: Callable[[str], None] | None = None,
                   show_progress: bool | None = None, resume: bool = False) -> ExperimentResult:
    """Plan, run every seed, and write ``out/results.json``, ``out/report.md`` and the plots.

    ``seed``: the first training seed (learned rows train at ``seed`` ... ``seed + preset.seeds - 1``)
    and the seed of evaluation episode 0 of every policy. Each finished run is added to
    ``out/partial-results.json`` as it ends; ``resume`` keeps the runs that file holds (made with the same
    preset and seed, else a ValueError) and runs only the others. The file is removed once results.json
    is written.
    """
    if experiment not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {experiment!r}; known: {', '.join(EXPERIMENTS)}")
    log = log or _stderr_line
    preset = preset.for_experiment(experiment)
    out.mkdir(parents=True, exist_ok=True)
    started_utc = datetime.now(UTC).isoformat(timespec="seconds")
    started = time.perf_counter()
    specs = expand_seeds(PLANS[experiment](preset, out), preset.seeds, first_seed=seed)
    partial = PartialResults(out / PARTIAL_NAME, experiment, preset, seed)
    finished = partial.load() if resume else []
    done = [spec for spec in specs if any(run.spec == spec for run in finished)]
    notes = []
    if finished:
        log(f"resuming: {len(done)} of {len(specs)} runs are in {partial.path}")
        notes.append(f"Resumed: {len(done)} of the {len(specs)} runs were made by an earlier, interrupted invocation "
                     "of this command; the wall time counts this invocation only.")
    partial.save(finished)

    def keep(run: ExperimentRun) -> None:
        finished.append(run)
        partial.save(finished)

    execute_plan([spec for spec in specs if spec not in done], preset, device=device, seed=seed, jobs=jobs, log=log,
                 show_progress=show_progress, on_result=keep)
    runs = [next(run for run in finished if run.spec == spec) for spec in specs]
    result = ExperimentResult(experiment=experiment, preset=preset, command=command, machine=machine_info(device),
                              started_utc=started_utc, wall_s=time.perf_counter() - started, runs=runs,
                              eval_seed=seed, notes=notes)
    write_results(result, out)  # first, so that nothing a picture could break is lost
    partial.path.unlink(missing_ok=True)
    try:
        result.trajectories = draw_trajectories(result, out, device)
    except Exception as exc:  # noqa: BLE001 - the pictures are an extra; the results are already written
        log(f"trajectory pictures not drawn ({type(exc).__name__}: {exc}); results.json and report.md are written")
        return result
    if result.trajectories:
        write_results(result, out)
    return result


def rewrite_report(out: Path, experiment: str) -> ExperimentResult:
    """Render ``out/report.md``, the plots and results.json's derived parts (intervals, claims) again from
    ``out/results.json`` (nothing is trained); a ValueError, before anything is written, if that file holds
    another experiment or an older schema."""
    path = out / "results.json"
    if not path.exists():
        raise FileNotFoundError(f"no {path}: run the experiment first")
    result = load_results(path)
    if result.experiment != experiment:
        raise ValueError(f"it holds the {result.experiment!r} experiment, not {experiment!r}")
    result = _with_generated_scenes(result, out)
    write_results(result, out)
    return result


def _with_generated_scenes(result: ExperimentResult, out: Path) -> ExperimentResult:
    """``result`` with its runs pointed at scenes that exist: the sweeps' generated cities are not committed,
    so where a run's scene file is missing (a fresh clone, another working folder) the plan writes them to
    ``out/scenes`` again from the preset's seeds, the same cities, and the runs read them from there."""
    missing = {run.spec.scene for run in result.runs
               if run.spec.scene.endswith(".json") and not Path(run.spec.scene).is_file()}
    if not missing:
        return result
    written = {Path(spec.scene).name: spec.scene for spec in PLANS[result.experiment](result.preset, out)}
    runs = [dataclasses.replace(run, spec=dataclasses.replace(run.spec, scene=written[Path(run.spec.scene).name]))
            if run.spec.scene in missing and Path(run.spec.scene).name in written else run for run in result.runs]
    return dataclasses.replace(result, runs=runs)


__all__ = ["CURVE_METRICS", "Evaluation", "ExperimentResult", "ExperimentRun", "ResultsSchemaError", "describe_plan",
           "estimated_cost_s", "execute_plan", "execute_run", "load_results", "machine_info", "preset_from_dict",
           "read_curves", "rewrite_report", "run_experiment", "write_results"]
