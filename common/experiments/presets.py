"""How big each experiment of section 6 is: one frozen :class:`Preset` per scale.

* ``smoke`` — every experiment finishes in a minute or a few on a 2-core CPU (CI runs them all).
  Tiny scenes, 20-slot episodes, a few hundred env steps, narrow networks, two seeds. The numbers
  only show that the pipeline works; nothing has learned anything.
* ``cpu`` — fits a 2-core machine: each experiment at most ~2 hours with ``--jobs 2`` (an estimate from
  measured per-step costs and from what the experiments took over it, see :data:`CPU_EXPERIMENTS` and
  :mod:`~disastervc.common.experiments.budget`), with 3 training seeds for the main comparison and the
  ablation and 50 evaluation episodes per mode, grids reduced where the budget forces it (each report
  says which and why).
* ``paper`` — the paper's scale (section 6: P/U/snr0 grids, T = 400, 50 evaluation episodes, the
  full 5 x 4 grid of Table 2, 16 actors, 3 seeds). Meant for a machine with a GPU and many cores.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from disastervc.common.algos.config import ALGO_NAMES

PLANNER_NAMES = ("sp-ga", "random")
ALL_ALGORITHMS = (*ALGO_NAMES, *PLANNER_NAMES)
"""The six algorithms of section 6.3, ours first, then the learned and the planned baselines."""
EXPERIMENTS = ("main", "ablation", "heads-bk", "pois", "uvs", "snr")
EVAL_MODES = ("sampled", "greedy")
"""How a learned policy acts in evaluation (``--policy-option greedy=true`` is the second)."""
PLANNER_MODE = "planned"
"""The one evaluation of a planner (SP (GA), random), compared against either mode of a learned row."""
HEADS_BK_DESIGNS = ("grid", "cross")


@dataclass(frozen=True)
class CityShape:
    """Workzone of the generated scenes of the P and U sweeps (``generate_city``'s CitySpec fields)."""

    workzone_m: tuple[float, float, float] = (1000.0, 1000.0, 200.0)
    block_m: float = 125.0
    plaza_radius_m: float = 90.0
    seed: int = 0
    """Scene seed: fixed, so every algorithm of a sweep sees the same city."""

    def __post_init__(self) -> None:
        if len(self.workzone_m) != 3 or not all(v > 0 for v in self.workzone_m):
            raise ValueError(f"workzone_m must be three positive sizes, got {self.workzone_m!r}")
        if not (self.block_m > 0 and self.plaza_radius_m >= 0):
            raise ValueError(f"block_m must be > 0 and plaza_radius_m >= 0, got {self.block_m}, "
                             f"{self.plaza_radius_m}")


@dataclass(frozen=True)
class Preset:
    """One scale of every experiment. Budgets are per training run; grids are the sweep settings."""

    name: str
    description: str
    env_steps: int
    """Env steps (all envs together) of each learned training run."""
    eval_episodes: int
    """Evaluation episodes per (setting, algorithm); the paper averages 50."""
    scene: str
    """Scene of main, ablation, heads-bk and snr (a bundled name); P and U sweeps generate theirs."""
    city: CityShape
    poi_grid: tuple[int, ...]
    """P of the pois sweep (U = ``sweep_uvs``, snr0 = 15 dB)."""
    uv_grid: tuple[int, ...]
    """U of the uvs sweep (P = ``sweep_pois``)."""
    snr_grid_db: tuple[float, ...]
    """snr0 of the snr sweep (on ``scene``)."""
    heads_grid: tuple[int, ...]
    """H of Table 2."""
    bk_grid: tuple[int, ...]
    """b_K of Table 2."""
    sweep_pois: int = 250
    sweep_uvs: int = 2
    T: int | None = None
    """Episode length override for training and evaluation; None keeps the scene's (400 for the city)."""
    actors: int = 1
    """Rollout workers of the serial trainer (each steps one learner batch's worth of envs)."""
    algo_overrides: tuple[tuple[str, Any], ...] = ()
    """AlgoConfig overrides applied to every learned run (smoke uses narrow networks)."""
    checkpoint_every_updates: int = 200
    show_train_progress: bool = False
    """Draw SerialTrainer's own progress bar (worth it when a run takes minutes)."""
    seeds: int = 1
    """Training seeds per learned (setting, algorithm): each is trained once per seed (seeds ``--seed``,
    ``--seed`` + 1, ...); planners are evaluated once. Intervals bootstrap over these seeds."""
    eval_modes: tuple[str, ...] = EVAL_MODES
    """How learned policies act when evaluated: ``sampled`` (from the policy, with the episode's seed)
    and/or ``greedy`` (the most likely action). Each mode is its own ``eval_episodes`` episodes."""
    heads_bk_design: str = "grid"
    """Table 2's cells: ``grid`` (every H of ``heads_grid`` x every b_K of ``bk_grid``) or ``cross`` (H over
    ``heads_grid`` at b_K = 3 and b_K over ``bk_grid`` at H = 4, the paper's best: the cells the claims
    "H = 4 best" and "xi rises with b_K up to 3" are read from)."""
    budget_note: str = ""
    """What this preset spends on the experiment and why (the report prints it)."""
    per_experiment: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()
    """Field overrides per experiment (``(("main", (("seeds", 3),)), ...)``), applied by
    :meth:`for_experiment`; a resolved preset has none."""

    def __post_init__(self) -> None:
        for name in ("env_steps", "eval_episodes", "actors", "sweep_pois", "sweep_uvs", "checkpoint_every_updates",
                     "seeds"):
            _check_positive_int(name, getattr(self, name))
        if not self.eval_modes or not set(self.eval_modes) <= set(EVAL_MODES) or \
                len(set(self.eval_modes)) != len(self.eval_modes):
            raise ValueError(f"preset {self.name!r}: eval_modes must be distinct values of {EVAL_MODES}, "
                             f"got {self.eval_modes!r}")
        if self.heads_bk_design not in HEADS_BK_DESIGNS:
            raise ValueError(f"preset {self.name!r}: heads_bk_design must be one of {HEADS_BK_DESIGNS}, "
                             f"got {self.heads_bk_design!r}")
        self._check_per_experiment()
        if self.T is not None:
            _check_positive_int("T", self.T)
        for name in ("poi_grid", "uv_grid", "heads_grid", "bk_grid"):
            grid = getattr(self, name)
            if not grid:
                raise ValueError(f"preset {self.name!r}: {name} must not be empty")
            for value in grid:
                _check_positive_int(name, value)
            if len(set(grid)) != len(grid):
                raise ValueError(f"preset {self.name!r}: {name} has repeated values {grid}")
        if not self.snr_grid_db or not all(isinstance(v, int | float) and math.isfinite(v)
                                            for v in self.snr_grid_db):
            raise ValueError(f"preset {self.name!r}: snr_grid_db must be finite numbers, got {self.snr_grid_db!r}")
        if not self.scene:
            raise ValueError(f"preset {self.name!r}: scene must be a scene name or path")

    def _check_per_experiment(self) -> None:
        settable = {f.name for f in dataclasses.fields(self)} - {"name", "per_experiment"}
        for experiment, changes in self.per_experiment:
            if experiment not in EXPERIMENTS:
                raise ValueError(f"preset {self.name!r}: per_experiment names {experiment!r}; "
                                 f"known: {', '.join(EXPERIMENTS)}")
            unknown = sorted(key for key, _ in changes if key not in settable)
            if unknown:
                raise ValueError(f"preset {self.name!r}: per_experiment[{experiment!r}] sets unknown fields "
                                 f"{unknown}; settable: {sorted(settable)}")

    def for_experiment(self, experiment: str) -> Preset:
        """The preset as ``experiment`` runs it: its ``per_experiment`` overrides applied (and dropped)."""
        changes = dict(dict(self.per_experiment).get(experiment, ()))
        return dataclasses.replace(self, **changes, per_experiment=())

    @property
    def overrides(self) -> dict[str, Any]:
        return dict(self.algo_overrides)

    def sim_params(self, **extra: Any) -> dict[str, Any]:
        """SimParams overrides of every run: the T override (if any) and ``extra``."""
        params: dict[str, Any] = {} if self.T is None else {"T": self.T}
        params.update(extra)
        return params

    def replace(self, **changes: Any) -> Preset:
        """A copy with fields changed (``--env-steps`` and ``--eval-episodes`` of the CLI), validated."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["algo_overrides"] = {k: list(v) if isinstance(v, tuple) else v for k, v in self.algo_overrides}
        out["per_experiment"] = {experiment: dict(changes) for experiment, changes in self.per_experiment}
        return out


def _check_positive_int(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")


SMOKE = Preset(
    name="smoke",
    description="pipeline check: tiny scenes, T = 20, 300 env steps per run, narrow networks (minutes for all)",
    env_steps=300, eval_episodes=2, scene="tiny",
    city=CityShape(workzone_m=(300.0, 300.0, 100.0), block_m=75.0, plaza_radius_m=40.0),
    poi_grid=(12, 36), uv_grid=(2, 4), snr_grid_db=(13.0, 17.0),
    heads_grid=(1, 4), bk_grid=(1, 3), sweep_pois=24, sweep_uvs=2, T=20,
    # 30-transition batches = 2 sequences of 15: a learner update costs a fifth of the paper's
    algo_overrides=(("batch_size", 30), ("conv_channels", (8, 16)), ("fc_width", 64), ("pc_channels", 8),
                    ("ego_channels", (4, 8))),
    checkpoint_every_updates=1000, seeds=2,
    budget_note="a pipeline check: two seeds so that the bootstrap over seeds is exercised, two episodes per "
                "mode; nothing learns at 300 env steps.",
)
"""Scaled-down grids (P in {12, 36} on a 300 m city, U in {2, 4}, snr0 in {13, 17} dB, H in {1, 4} x
b_K in {1, 3}), two seeds; no setting equals one of the paper's, so the report lists the paper's numbers
beside "not run at this preset" and every claim is "not resolved"."""

CPU_EXPERIMENTS: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = (
    ("main", (("env_steps", 250_000), ("seeds", 3), ("budget_note",
        "3 seeds of the four learned rows and 50 episodes per mode (issue 13's protocol) at 250k env steps per "
        "run: where the full model's city-earthquake curves have passed zeta 0.85 (docs/results/learning.md, "
        "round 3), with room under 2 hours for a machine that is not idle."))),
    ("ablation", (("env_steps", 240_000), ("seeds", 3), ("budget_note",
        "3 seeds of the four variants at 50 episodes per mode; the four variants together cost about 8.9 ms a "
        "step, so 240k env steps per run fit 2 hours."))),
    ("heads-bk", (("env_steps", 350_000), ("heads_grid", (1, 4, 16)), ("bk_grid", (1, 2, 3, 4)),
                  ("heads_bk_design", "cross"), ("budget_note",
        "the full model at every cell (about 2.7 ms a step at b_K = 3, in proportion to b_K), so not the 20-cell "
        "grid: the cross through the paper's best cell, H in {1, 4, 16} at b_K = 3 and b_K in {1, 2, 3, 4} at "
        "H = 4 (6 cells, the ones the claims \"H = 4 best\" and \"xi peaks at b_K = 3\" read), 1 seed each "
        "(intervals over episodes only), 350k env steps per cell."))),
    ("pois", (("env_steps", 260_000), ("poi_grid", (175, 325, 475)), ("budget_note",
        "3 values of P (175 to 475, the claims' P = 475 included) x 6 algorithms at 50 episodes per mode, 1 seed "
        "(intervals over episodes only), 260k env steps per run: docs/results' pois-cpu was made at 350k and took "
        "2.47 h with --jobs 2, 40 min of it on shared cores, so the preset was cut to what fits 2 hours by "
        "what such plans took over their estimates."))),
    ("uvs", (("env_steps", 90_000), ("uv_grid", (6, 10)), ("budget_note",
        "cost grows with U, so U in {6, 10} only, the two settings the claims read, at 90k env steps per run and "
        "1 seed (intervals over episodes only). 150k was on course for 3.1 hours with --jobs 2 on idle cores "
        "(2026-12-20; the full model at U = 10 alone took 1.9 h), so 90k is what fits 2 hours. U = 2 is left out: "
        "the main comparison has it (on city-earthquake, 3 seeds at 250k), and on this sweep's generated city at "
        "120k env steps no learned row had left random's neighbourhood (zeta 0.36-0.41 against random's 0.22; an "
        "earlier, interrupted run), so a U = 2 point at this budget would only repeat that; 4 and 25 do not "
        "fit."))),
    ("snr", (("env_steps", 260_000), ("snr_grid_db", (13.0, 15.0, 17.0)), ("budget_note",
        "3 values of snr0 (13, 15, 17 dB; the serviced radius follows) x 6 algorithms at 50 episodes per mode, "
        "1 seed (intervals over episodes only), 260k env steps per run: docs/results' snr-cpu was made at 350k "
        "and took 2.15 h with --jobs 2, 50 min of it on shared cores, so the preset was cut to what fits 2 hours "
        "by what such plans took over their estimates."))),
)
"""The ``cpu`` preset's budget per experiment, sized with :mod:`~disastervc.common.experiments.budget`'s
per-step costs (measured on 2 idle cores, the default ``ego`` network) and what ``--jobs 2`` took over them
to at most ~2 hours each. ``tests/test_experiment_stats.py`` recomputes every estimate and holds it under
2 hours (``--jobs 1``) and about 2 hours (``--jobs 2``)."""

CPU = Preset(
    name="cpu",
    description="2-core CPU: each experiment at most ~2 hours (estimated from measured step costs) on "
                "city-earthquake or generated cities (T = 400), 50 evaluation episodes per mode",
    env_steps=250_000, eval_episodes=50, scene="city-earthquake", city=CityShape(),
    poi_grid=(175, 325, 475), uv_grid=(6, 10), snr_grid_db=(13.0, 15.0, 17.0),
    heads_grid=(1, 4, 16), bk_grid=(1, 2, 3, 4), actors=2, show_train_progress=True, per_experiment=CPU_EXPERIMENTS,
)
"""Per experiment (``CPU_EXPERIMENTS``, estimated with common/experiments/budget.py, runs one after another;
``--dry-run`` prints each estimate): main 250k env steps x 3 seeds; ablation 240k x 3 seeds; heads-bk 6 cells
of the cross through H = 4, b_K = 3, 350k x 1 seed; pois and snr 3 settings x 6 algorithms, 260k x 1 seed;
uvs U in {6, 10}, 90k x 1 seed. Two rollout workers per training run, as every run of
docs/results/learning.md."""

PAPER = Preset(
    name="paper",
    description="the paper's scale: 3M env steps per run, 16 actors, T = 400, 50 evaluation episodes, 3 seeds",
    env_steps=3_000_000, eval_episodes=50, scene="city-earthquake", city=CityShape(),
    poi_grid=(175, 250, 325, 400, 475), uv_grid=(2, 4, 6, 8, 10, 15, 20, 25),
    snr_grid_db=(13.0, 14.0, 15.0, 16.0, 17.0),
    heads_grid=(1, 2, 4, 8, 16), bk_grid=(1, 2, 3, 4), actors=16, show_train_progress=True, seeds=3,
    budget_note="the paper's grids with 3 seeds; days of CPU for the actors and a GPU for the learner.",
)
"""Section 6's grids: P from 175 to 475, U from 2 to 25, snr0 from 13 to 17 dB, H x b_K of Table 2,
3 training seeds per learned row. The paper does not state its training length; 3M env steps is ours
(its Figure 7a's curves flatten there). Needs a GPU (``--device cuda``) and days of CPU for the actors;
not meant for a laptop."""

PRESETS: dict[str, Preset] = {preset.name: preset for preset in (SMOKE, CPU, PAPER)}


def get_preset(name: str) -> Preset:
    """The preset called ``name``; an unknown name is a ValueError listing the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}") from None
