"""Means and 95% intervals of an experiment's rows, by a two-stage bootstrap over seeds and episodes.

A row is one (setting, algorithm) evaluated in one mode (``sampled`` or ``greedy`` for a learned
policy, ``planned`` for a planner): its seeds' per-episode values of a metric. The row's mean is the
mean of its seeds' episode means (every seed weighs the same). Its interval is the 2.5th and 97.5th
percentiles of that statistic over bootstrap replicates, each drawn by resampling the seeds with
replacement and then, within every seed drawn, its episodes with replacement: the interval holds
both the seed-to-seed spread of training and the episode-to-episode spread of evaluation. With one
seed it holds only the latter, and the report says so. The bootstrap's generator has a fixed seed,
so an interval is a function of the values alone (``--report-only`` renders the same report).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

BOOTSTRAP_REPLICATES = 2000
CONFIDENCE = 0.95
BOOTSTRAP_SEED = 20210814
"""Fixed (the paper's KDD 2021 date): the same values always give the same interval."""


@dataclass(frozen=True)
class Interval:
    """A row's mean and its bootstrap interval [low, high] (``seeds`` and ``episodes`` it rests on)."""

    mean: float
    low: float
    high: float
    seeds: int
    episodes: int
    """Episodes over all seeds."""

    def above(self, other: Interval) -> bool:
        """Separated and higher: this interval's low end is above the other's high end."""
        return self.low > other.high

    def separated(self, other: Interval) -> bool:
        return self.above(other) or other.above(self)

    def contains(self, value: float) -> bool:
        return self.low <= value <= self.high

    def to_json_dict(self) -> dict[str, float | int]:
        return {"mean": self.mean, "low": self.low, "high": self.high, "seeds": self.seeds,
                "episodes": self.episodes}


def bootstrap_interval(per_seed: Sequence[Sequence[float]], replicates: int = BOOTSTRAP_REPLICATES,
                       confidence: float = CONFIDENCE, seed: int = BOOTSTRAP_SEED) -> Interval:
    """Mean of the seeds' means and its two-stage bootstrap interval (module docstring).

    ``per_seed``: one sequence of per-episode values per seed, each non-empty; seeds may hold
    different numbers of episodes.
    """
    groups = [np.asarray(values, dtype=np.float64) for values in per_seed]
    if not groups or any(group.size == 0 for group in groups):
        raise ValueError("bootstrap_interval needs at least one seed, each with at least one episode")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    rng = np.random.default_rng(seed)
    n_seeds = len(groups)
    # every (replicate, slot) draws its own episode resample of whichever seed lands in that slot
    resampled_means = np.empty((n_seeds, replicates, n_seeds))
    for index, group in enumerate(groups):
        picks = rng.integers(0, group.size, size=(replicates, n_seeds, group.size))
        resampled_means[index] = group[picks].mean(axis=2)
    chosen = rng.integers(0, n_seeds, size=(replicates, n_seeds))
    slots = np.arange(n_seeds)[None, :]
    replicate_means = resampled_means[chosen, np.arange(replicates)[:, None], slots].mean(axis=1)
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(replicate_means, [tail, 1.0 - tail])
    mean = float(np.mean([group.mean() for group in groups]))
    # a quantile can fall a rounding error outside [min, max] of identical values: keep mean inside
    return Interval(mean=mean, low=min(float(low), mean), high=max(float(high), mean), seeds=n_seeds,
                    episodes=int(sum(group.size for group in groups)))
