"""How big each experiment of section 6 is: one frozen :class:`Preset` per scale.

* ``smoke`` — every experiment finishes in well under a minute on a 2-core CPU (CI runs them all).
  Tiny scenes, 20-slot episodes, a few hundred env steps, narrow networks. The numbers only show
  that the pipeline works; nothing has learned anything.
* ``cpu`` — fits a 2-core laptop: the main comparison (six algorithms) plus the ablation (four
  variants) took 40 minutes run side by side (see :data:`CPU` for the arithmetic).
* ``paper`` — the paper's scale (section 6: P/U/snr0 grids, T = 400, 50 evaluation episodes, the
  full 5 x 4 grid of Table 2, 16 actors). Meant for a machine with a GPU and many cores.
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

    def __post_init__(self) -> None:
        for name in ("env_steps", "eval_episodes", "actors", "sweep_pois", "sweep_uvs", "checkpoint_every_updates"):
            _check_positive_int(name, getattr(self, name))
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
    algo_overrides=(("batch_size", 30), ("conv_channels", (8, 16)), ("fc_width", 64), ("pc_channels", 8)),
    checkpoint_every_updates=1000,
)
"""Scaled-down grids (P in {12, 36} on a 300 m city, U in {2, 4}, snr0 in {13, 17} dB, H in {1, 4} x
b_K in {1, 3}); no setting equals one of the paper's, so the report lists the paper's numbers beside
"not run at this preset"."""

CPU = Preset(
    name="cpu",
    description="2-core CPU: 150k env steps per run on city-earthquake (T = 400), 10 evaluation episodes",
    env_steps=150_000, eval_episodes=10, scene="city-earthquake", city=CityShape(),
    poi_grid=(175, 325, 475), uv_grid=(2, 4, 10), snr_grid_db=(13.0, 15.0, 17.0),
    heads_grid=(1, 4, 16), bk_grid=(1, 3), show_train_progress=True,
)
"""Estimate, from the serial trainer measured on this 2-core machine (city-earthquake, T = 400, one
actor of 10 envs, 1.5k-4.5k-step runs with the CPU otherwise idle): drl-disastervc ~100 env steps/s
(pixel control dominates), w/o PC ~400, w/o MHRA ~570, w/o both ~900, IMPACT ~930, CA2C ~1650,
IMPALA ~1800. At 150k steps per run: main = 25 + 2.7 + 1.5 + 1.4 min of training, ablation = 25 +
6.3 + 4.4 + 2.8 min, plus 10-20 s of (sampled) evaluation per run. Measured on 2026-12-12: the two run
at once with ``--jobs 2`` each took 35 and 40 min of wall time (docs/results/README.md). Each
sweep (3 settings x six algorithms) is ~1.5-2 h; heads-bk (H in {1, 4, 16} x b_K in {1, 3}) ~2.5 h."""

PAPER = Preset(
    name="paper",
    description="the paper's scale: 3M env steps per run, 16 actors, T = 400, 50 evaluation episodes",
    env_steps=3_000_000, eval_episodes=50, scene="city-earthquake", city=CityShape(),
    poi_grid=(175, 250, 325, 400, 475), uv_grid=(2, 4, 6, 8, 10, 15, 20, 25),
    snr_grid_db=(13.0, 14.0, 15.0, 16.0, 17.0),
    heads_grid=(1, 2, 4, 8, 16), bk_grid=(1, 2, 3, 4), actors=16, show_train_progress=True,
)
"""Section 6's grids: P from 175 to 475, U from 2 to 25, snr0 from 13 to 17 dB, H x b_K of Table 2.
The paper does not state its training length; 3M env steps is ours (its Figure 7a's curves flatten
there). Needs a GPU (``--device cuda``) and days of CPU for the actors; not meant for a laptop."""

PRESETS: dict[str, Preset] = {preset.name: preset for preset in (SMOKE, CPU, PAPER)}


def get_preset(name: str) -> Preset:
    """The preset called ``name``; an unknown name is a ValueError listing the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}") from None
