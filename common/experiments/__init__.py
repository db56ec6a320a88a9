"""The paper's experiments (section 6): presets, plans of runs, the runner, reports and plots.

``dvc-experiment main --preset smoke`` is the command line; :func:`run_experiment` the library call.
"""

from disastervc.common.experiments.plans import PLANS, RunSpec
from disastervc.common.experiments.presets import ALL_ALGORITHMS, EXPERIMENTS, PRESETS, CityShape, Preset, get_preset
from disastervc.common.experiments.runner import ExperimentResult, RunResult, execute_plan, run_experiment

__all__ = [
    "ALL_ALGORITHMS", "EXPERIMENTS", "PLANS", "PRESETS", "CityShape", "ExperimentResult", "Preset", "RunResult",
    "RunSpec", "execute_plan", "get_preset", "run_experiment",
]
