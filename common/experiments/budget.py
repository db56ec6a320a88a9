"""What an experiment costs, estimated before it runs: the ETA's weights and each preset's budget statement.

Nothing here is measured at run time. The per-env-step costs below were measured on 2026-12-15 (commit
``facc7cf``) with the serial trainer on this project's 2-core machine, otherwise idle: city-earthquake,
T = 400, U = 2, two rollout workers of the preset's envs, the default ``ego`` network, two torch threads,
the rate between a 2k- and a 10k-step run of each (``tools/step_costs.py`` repeats it). Two short runs
at once with one thread each (``--jobs 2``) made about 1.1 x the env steps of one run with two threads;
the experiments since did not bear that out: at ``--jobs 2`` the full model trained at 115-125 env steps
a second beside a baseline (main, snr, pois; the rate below is 364 for one run), and the experiments with
baselines took up to 1.63 x their estimates (docs/results/README.md has each one's wall time). So the
``--jobs 1`` estimate is not an upper bound for ``--jobs 2``; :data:`JOBS_2_OVER_ESTIMATE` holds what the
experiments took over it, and the budget statement gives both. Assumptions on top, stated in every
report: a run's training and evaluation cost grows in proportion to U / 2 (the simulator and the per-UV
policy both scale with the UVs), drl-disastervc's training cost in proportion to b_K / 3 (each batch is
trained on b_K times; the measurement is at b_K = 3), and a CPU shared with other work is slower.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from disastervc.common.experiments.plans import RunSpec
from disastervc.common.experiments.presets import Preset

SECONDS_PER_STEP = {"impact": 1 / 750, "ca2c": 1 / 1530, "impala": 1 / 1600}
"""Serial-trainer seconds per env step of the baselines (measured, see the module docstring)."""
DRL_SECONDS_PER_STEP = {(True, True): 1 / 364, (False, True): 1 / 435, (True, False): 1 / 445,
                        (False, False): 1 / 630}
"""drl-disastervc keyed by (use_pc, use_mhra), at b_K = 3 (measured)."""
MEASURED_B_K = 3
EVAL_SECONDS_PER_SLOT = {"sp-ga": 1.15e-3, "random": 8e-5}
"""One evaluation slot (all UVs' moves and the simulator step) of a planner, measured over 20 episodes."""
LEARNED_EVAL_SECONDS_PER_SLOT = 3e-4
"""One slot of a learned policy's evaluation (episodes batched, one forward pass for all), measured."""
SETUP_S = 2.0
"""Building the envs and the models of a training run."""
TWO_HOURS_S = 7200.0
"""The issue's ceiling for one experiment at the ``cpu`` preset on 2 cores."""
ABOUT_TWO_HOURS_S = 1.05 * TWO_HOURS_S
"""The ``cpu`` preset's "at most ~2 hours" for the ``--jobs 2`` expectation: 2 h and 5%, the 2.06 h that the
ablation (240k env steps) took with 40 of its minutes on shared cores."""
JOBS_2_OVER_ESTIMATE = {"drl-disastervc only": 1.13, "with baselines": 1.63}
"""Wall time at ``--jobs 2`` over the ``--jobs 1`` estimate, the largest seen in each kind of plan at the
``cpu`` preset (docs/results/README.md): heads-bk 0.98 (idle cores) and ablation 1.13 (40 min shared),
whose runs are all drl-disastervc; main 1.49, snr 1.32, pois 1.52 (each partly on shared cores), uvs at
150k env steps about 1.59 (idle; 2026-12-20: nine of its twelve runs had finished on that course, the tenth
was half done, when the machine was lost) and uvs at 90k 1.63 (2026-12-23, 2.02 h; a nice'd install for 30
minutes and a test suite for the last 13 beside it), whose runs pair the full model with the baselines.
One run of drl-disastervc beside a baseline took 2.4-3.2 x its own ``--jobs 1`` estimate (pois at U = 2,
uvs at U = 6 and 10), beside another drl-disastervc run 1.5-1.8 x (heads-bk): the baselines slow it down
more than a second full model does.
At U = 10 a single run with two threads (``--jobs 1``) made 34 env steps a second between its 1k-th and
4k-th (2026-12-23), against the 73 that U / 2 assumes, so ``--jobs 1`` is no faster there."""


def _uv_factor(spec: RunSpec) -> float:
    return max(1.0, float(spec.setting.get("U", 2)) / 2.0)


def training_s_per_step(spec: RunSpec) -> float:
    """Estimated seconds per env step of training ``spec`` (0 for a planner)."""
    if not spec.learned:
        return 0.0
    if spec.algo == "drl-disastervc":
        key = (bool(spec.algo_overrides.get("use_pc", True)), bool(spec.algo_overrides.get("use_mhra", True)))
        per_step = DRL_SECONDS_PER_STEP[key] * float(spec.algo_overrides.get("b_K", MEASURED_B_K)) / MEASURED_B_K
    else:
        per_step = SECONDS_PER_STEP[spec.algo]
    return per_step * _uv_factor(spec)


def evaluation_s(spec: RunSpec, preset: Preset) -> float:
    """Estimated seconds of every evaluation of one trained policy (each mode) or of a planner (once)."""
    slots = preset.eval_episodes * (preset.T or 400) * _uv_factor(spec)
    if not spec.learned:
        return slots * EVAL_SECONDS_PER_SLOT[spec.algo]
    return slots * LEARNED_EVAL_SECONDS_PER_SLOT * len(preset.eval_modes)


def run_cost_s(spec: RunSpec, preset: Preset) -> float:
    """One seed of ``spec``: training (learned) and evaluation."""
    if not spec.learned:
        return evaluation_s(spec, preset)
    return SETUP_S + preset.env_steps * training_s_per_step(spec) + evaluation_s(spec, preset)


@dataclass(frozen=True)
class BudgetEstimate:
    """An experiment's estimated cost at a preset (every seed of every learned run, every evaluation)."""

    trainings: int
    """Training runs: learned (setting, algorithm) pairs x seeds."""
    evaluations: int
    """Evaluations of ``eval_episodes`` episodes each (learned: one per mode and seed; planners: one)."""
    training_s: float
    evaluation_s: float
    jobs_2_factor: float
    """What ``--jobs 2`` took over this kind of plan's estimate (:data:`JOBS_2_OVER_ESTIMATE`)."""

    @property
    def total_s(self) -> float:
        """The ``--jobs 1`` estimate from the per-step costs."""
        return self.training_s + self.evaluation_s

    @property
    def jobs_2_s(self) -> float:
        """What ``--jobs 2`` (how docs/results' experiments ran) is expected to take: the largest ratio of
        wall time to estimate seen in this kind of plan, times the estimate."""
        return self.total_s * self.jobs_2_factor

    def statement(self, preset: Preset) -> str:
        """One sentence for the report: what was spent and what it is estimated to cost."""
        return (f"{self.trainings} training run(s) of {preset.env_steps:,} env steps ({preset.seeds} seed(s) per "
                f"learned row) and {self.evaluations} evaluation(s) of {preset.eval_episodes} episodes: estimated "
                f"{_hours(self.training_s)} of training and {_hours(self.evaluation_s)} of evaluation, "
                f"{_hours(self.total_s)} in all on 2 idle cores with --jobs 1 (an estimate from per-step costs "
                "measured once, see common/experiments/budget.py, not a measurement of this run); with --jobs 2 "
                f"about {_hours(self.jobs_2_s)} (plans of this kind took up to {self.jobs_2_factor:.2f}x their "
                "estimate with --jobs 2 on these 2 cores)")


def _hours(seconds: float) -> str:
    return f"{seconds / 60:.1f} min" if seconds < 3600 else f"{seconds / 3600:.2f} h"


def estimate(specs: Iterable[RunSpec], preset: Preset) -> BudgetEstimate:
    """The cost of ``specs`` (a plan, one spec per (setting, algorithm)) at ``preset``'s seeds and modes."""
    trainings = evaluations = 0
    training = evaluation = 0.0
    specs = list(specs)
    baselines = any(spec.learned and spec.algo != "drl-disastervc" for spec in specs)
    factor = JOBS_2_OVER_ESTIMATE["with baselines" if baselines else "drl-disastervc only"]
    for spec in specs:
        if spec.learned:
            trainings += preset.seeds
            evaluations += preset.seeds * len(preset.eval_modes)
            training += preset.seeds * (SETUP_S + preset.env_steps * training_s_per_step(spec))
            evaluation += preset.seeds * evaluation_s(spec, preset)
        else:
            evaluations += 1
            evaluation += evaluation_s(spec, preset)
    return BudgetEstimate(trainings=trainings, evaluations=evaluations, training_s=training, evaluation_s=evaluation,
                          jobs_2_factor=factor)
