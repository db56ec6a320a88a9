"""The paper's experiments (section 6): presets, plans of runs, the runner, intervals, claims, reports, plots.

``dvc-experiment main --preset smoke`` is the command line; :func:`run_experiment` the library call.
"""

from disastervc.common.experiments.budget import BudgetEstimate, estimate
from disastervc.common.experiments.claims import ClaimCheck, check_claims
from disastervc.common.experiments.plans import PLANS, RunSpec, expand_seeds
from disastervc.common.experiments.presets import ALL_ALGORITHMS, EXPERIMENTS, PRESETS, CityShape, Preset, get_preset
from disastervc.common.experiments.results import (
    Evaluation,
    ExperimentResult,
    ExperimentRun,
    ResultsSchemaError,
    Row,
    load_results,
)
from disastervc.common.experiments.runner import execute_plan, run_experiment
from disastervc.common.experiments.stats import Interval, bootstrap_interval

__all__ = [
    "ALL_ALGORITHMS", "EXPERIMENTS", "PLANS", "PRESETS", "BudgetEstimate", "CityShape", "ClaimCheck", "Evaluation",
    "ExperimentResult", "ExperimentRun", "Interval", "Preset", "ResultsSchemaError", "Row", "RunSpec",
    "bootstrap_interval", "check_claims", "estimate", "execute_plan", "expand_seeds", "get_preset", "load_results",
    "run_experiment",
]
