"""What an experiment produced, as ``results.json`` holds it (schema 2), and its rows with intervals.

An :class:`ExperimentRun` is one training run (a learned spec at one seed) with its evaluations, one per
mode, or one planner's evaluation. A :class:`Row` pools the runs of one (setting, algorithm) over
seeds; its :meth:`Row.interval` is the bootstrap of :mod:`~disastervc.common.experiments.stats`.
Schema 1 files (one seed, means and standard deviations only, before 2026-12-15) cannot give an
interval: :func:`load_results` refuses them with :class:`ResultsSchemaError`, saying to re-run.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from disastervc.common.evaluation import METRIC_NAMES
from disastervc.common.experiments.plans import SWEEP_VARIABLES, RunSpec
from disastervc.common.experiments.presets import PLANNER_MODE, CityShape, Preset
from disastervc.common.experiments.stats import Interval, bootstrap_interval

SCHEMA_VERSION = 2
PARTIAL_NAME = "partial-results.json"
"""The runs of an experiment finished so far (:class:`PartialResults`), beside where results.json will be."""


class ResultsSchemaError(ValueError):
    """A results.json this code cannot render (an older schema, or not an experiment's results)."""


class ResumeError(ValueError):
    """A partial-results.json that ``--resume`` cannot go on from (another schema, preset or seed)."""


@dataclass
class Evaluation:
    """One evaluation of one policy: every episode's value of every metric of METRIC_NAMES."""

    mode: str
    """``sampled``, ``greedy`` (learned policies) or ``planned`` (planners)."""
    episodes: dict[str, list[float]]
    wall_s: float

    @property
    def count(self) -> int:
        return len(self.episodes["xi"])

    def summary(self, metric: str) -> dict[str, float]:
        values = np.asarray(self.episodes[metric], dtype=np.float64)
        return {"mean": float(values.mean()), "std": float(values.std(ddof=0))}

    def to_json_dict(self) -> dict[str, Any]:
        return {"mode": self.mode, "episodes": self.episodes, "wall_s": self.wall_s}


@dataclass
class ExperimentRun:
    """One run: a learned spec at one training seed (trained, then evaluated in each mode) or a planner."""

    spec: RunSpec
    evaluations: dict[str, Evaluation]
    train: dict[str, Any] | None
    """env_steps, updates, episodes, wall_s of the training run; None for planners."""
    curves: dict[str, list[list[float]]]
    """metric -> [[env_steps, value], ...] from the run's TensorBoard files (empty for planners)."""

    @property
    def primary(self) -> Evaluation:
        """The evaluation progress lines and single numbers use: sampled (learned) or planned."""
        return self.evaluations.get("sampled") or next(iter(self.evaluations.values()))

    @property
    def metrics(self) -> dict[str, dict[str, float]]:
        """metric -> {"mean", "std"} of :attr:`primary` over its episodes."""
        return {name: self.primary.summary(name) for name in METRIC_NAMES}

    @property
    def eval_wall_s(self) -> float:
        return sum(evaluation.wall_s for evaluation in self.evaluations.values())

    def to_json_dict(self) -> dict[str, Any]:
        return {"spec": dataclasses.asdict(self.spec), "train": self.train, "curves": self.curves,
                "evaluations": {mode: e.to_json_dict() for mode, e in self.evaluations.items()}}


@dataclass
class Row:
    """The runs of one (setting, algorithm) over its seeds."""

    runs: list[ExperimentRun]

    @property
    def spec(self) -> RunSpec:
        return self.runs[0].spec

    @property
    def label(self) -> str:
        return self.spec.label

    @property
    def setting(self) -> dict[str, float]:
        return self.spec.setting

    @property
    def learned(self) -> bool:
        return self.spec.learned

    @property
    def modes(self) -> tuple[str, ...]:
        return tuple(self.runs[0].evaluations)

    def evaluation_mode(self, mode: str) -> str:
        """The mode that answers ``mode``: a planner's one evaluation stands for every mode."""
        return mode if self.learned else PLANNER_MODE

    def interval(self, mode: str, metric: str) -> Interval:
        return self._intervals[(self.evaluation_mode(mode), metric)]

    @cached_property
    def _intervals(self) -> dict[tuple[str, str], Interval]:
        return {(mode, metric): bootstrap_interval([run.evaluations[mode].episodes[metric] for run in self.runs])
                for mode in self.modes for metric in METRIC_NAMES}

    def to_json_dict(self) -> dict[str, Any]:
        return {"label": self.label, "algo": self.spec.algo, "setting": self.setting,
                "architecture": self.spec.architecture, "seeds": [run.spec.seed for run in self.runs],
                "intervals": {mode: {metric: self.interval(mode, metric).to_json_dict() for metric in METRIC_NAMES}
                              for mode in self.modes}}


@dataclass
class ExperimentResult:
    """Everything the report and the plots are made from (also ``results.json``)."""

    experiment: str
    preset: Preset
    command: str
    machine: dict[str, Any]
    started_utc: str
    wall_s: float
    runs: list[ExperimentRun]
    eval_seed: int = 0
    """Seed of evaluation episode 0 for every policy (episode i: eval_seed + i)."""
    notes: list[str] = field(default_factory=list)
    trajectories: list[dict[str, Any]] = field(default_factory=list)
    """Figure 3's pictures drawn after the runs (:mod:`.trajectories`): label, algo, seed, path, metrics."""

    @property
    def sweep_variable(self) -> str | None:
        return SWEEP_VARIABLES.get(self.experiment)

    @cached_property
    def rows(self) -> list[Row]:
        """One row per (setting, algorithm), in plan order."""
        grouped: dict[Any, list[ExperimentRun]] = {}
        for run in self.runs:
            grouped.setdefault(run.spec.row, []).append(run)
        return [Row(runs) for runs in grouped.values()]

    def row(self, label: str, **setting: float) -> Row | None:
        """The row of ``label`` whose setting has the given values (the first one, if several)."""
        for candidate in self.rows:
            if candidate.label == label and all(float(candidate.setting.get(k, np.nan)) == float(v)
                                                for k, v in setting.items()):
                return candidate
        return None

    @property
    def modes(self) -> tuple[str, ...]:
        """The learned rows' evaluation modes (the preset's)."""
        return tuple(self.preset.eval_modes)

    def to_json_dict(self) -> dict[str, Any]:
        return {"schema": SCHEMA_VERSION, "experiment": self.experiment, "preset": self.preset.to_dict(),
                "command": self.command, "machine": self.machine, "started_utc": self.started_utc,
                "wall_s": self.wall_s, "eval_seed": self.eval_seed, "notes": self.notes,
                "trajectories": self.trajectories,
                "sweep_variable": self.sweep_variable, "runs": [run.to_json_dict() for run in self.runs],
                "rows": [row.to_json_dict() for row in self.rows]}


def preset_from_dict(values: dict[str, Any]) -> Preset:
    """Inverse of :meth:`Preset.to_dict` (JSON lists back to tuples)."""
    fields = dict(values)
    fields["city"] = CityShape(**{**fields["city"], "workzone_m": tuple(fields["city"]["workzone_m"])})
    for name in ("poi_grid", "uv_grid", "snr_grid_db", "heads_grid", "bk_grid", "eval_modes"):
        if name in fields:
            fields[name] = tuple(fields[name])
    fields["algo_overrides"] = tuple((k, tuple(v) if isinstance(v, list) else v)
                                     for k, v in fields["algo_overrides"].items())
    fields["per_experiment"] = tuple((name, tuple(changes.items()))
                                     for name, changes in dict(fields.get("per_experiment", {})).items())
    return Preset(**fields)


def _spec_from_dict(values: dict[str, Any]) -> RunSpec:
    overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in values["algo_overrides"].items()}
    return RunSpec(**{**values, "algo_overrides": overrides})


def _run_from_dict(values: dict[str, Any]) -> ExperimentRun:
    evaluations = {mode: Evaluation(mode=e["mode"], episodes=e["episodes"], wall_s=e["wall_s"])
                   for mode, e in values["evaluations"].items()}
    return ExperimentRun(spec=_spec_from_dict(values["spec"]), evaluations=evaluations, train=values["train"],
                     curves=values["curves"])


def load_results(path: Path) -> ExperimentResult:
    """A ``results.json`` back as the ExperimentResult it was written from (to redraw plots or report).

    Raises :class:`ResultsSchemaError` for a file of another schema, saying what to do.
    """
    data = json.loads(Path(path).read_text())
    if not isinstance(data, dict) or "experiment" not in data or "runs" not in data:
        raise ResultsSchemaError(f"{path} is not an experiment's results.json")
    schema = data.get("schema", 1)
    if schema != SCHEMA_VERSION:
        raise ResultsSchemaError(
            f"{path} has results schema {schema} (written by an older dvc-experiment: one seed, means and "
            f"standard deviations, no per-episode values), and this version renders schema {SCHEMA_VERSION} "
            "(intervals over seeds and episodes); its report.md stays valid as written. Re-run the experiment "
            "to render it with intervals")
    return ExperimentResult(experiment=data["experiment"], preset=preset_from_dict(data["preset"]),
                            command=data["command"], machine=data["machine"], started_utc=data["started_utc"],
                            wall_s=data["wall_s"], runs=[_run_from_dict(run) for run in data["runs"]],
                            eval_seed=int(data.get("eval_seed", 0)), notes=list(data.get("notes", [])),
                            trajectories=list(data.get("trajectories", [])))


@dataclass(frozen=True)
class PartialResults:
    """``partial-results.json``: the runs finished so far, rewritten after each (``--resume`` reads it)."""

    path: Path
    experiment: str
    preset: Preset
    eval_seed: int

    def _identity(self) -> dict[str, Any]:
        return {"experiment": self.experiment, "preset": self.preset.to_dict(), "eval_seed": self.eval_seed}

    def save(self, runs: list[ExperimentRun]) -> None:
        document = {"schema": SCHEMA_VERSION, **self._identity(), "runs": [run.to_json_dict() for run in runs]}
        temporary = self.path.with_suffix(".json.tmp")
        temporary.write_text(json.dumps(document, allow_nan=False) + "\n")
        temporary.replace(self.path)  # a kill mid-write leaves the previous file whole

    def load(self) -> list[ExperimentRun]:
        """The runs of the file, if any; a :class:`ResumeError` if they were made with another preset or seed."""
        if not self.path.is_file():
            return []
        data = json.loads(self.path.read_text())
        if data.get("schema") != SCHEMA_VERSION:
            raise ResumeError(f"{self.path} has schema {data.get('schema')}, not {SCHEMA_VERSION}: delete it "
                                     "to start again")
        made = {key: data.get(key) for key in self._identity()}
        if made != json.loads(json.dumps(self._identity())):
            differs = sorted(key for key, value in json.loads(json.dumps(self._identity())).items()
                             if made[key] != value)
            raise ResumeError(f"{self.path} was made with another {', '.join(differs)} than this command's: run "
                             "with the same preset, options and --seed, or without --resume to start again")
        return [_run_from_dict(run) for run in data["runs"]]
