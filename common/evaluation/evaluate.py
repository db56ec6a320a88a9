"""Evaluation protocol of section 6.2: run a policy for whole episodes (T slots) N times (50 in the
paper) and report the mean of the four metrics of eqs 4-7 and the energy used.

Every number comes from the simulator's own metrics after the last step, so planners and learned
policies are scored by one implementation. Episode ``i`` uses seed ``seed + i`` for both the env and the
policy. This is the one evaluation protocol: ``dvc-eval``, the experiments and both trainers' final
evaluations (``dvc-train``, ``dvc-cluster up``) call :func:`evaluate`.

A policy that also implements :class:`BatchPolicy` (the learned ones) plays up to ``BATCH_EPISODES``
episodes side by side in one :class:`~disastervc.common.sim.batched.BatchedDisasterSim`, one forward
pass per slot for all of them, each episode drawing its actions from its own generator seeded
``seed + i``: the same episodes, numbers and seeds as one at a time (tests/test_learned_eval.py checks it),
several times faster.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from tqdm import tqdm

from disastervc.common.sim.batched import BatchedDisasterSim
from disastervc.common.sim.core import EPISODE_METRIC_NAMES, METRIC_NAMES
from disastervc.common.sim.env import DisasterSimEnv
from disastervc.common.sim.params import SimParams
from disastervc.common.sim.scene import Scene

MEAN_NAMES = EPISODE_METRIC_NAMES
"""What :meth:`EvalResult.means` gives (and the trainers' summary.json ``evaluation`` holds)."""
DEFAULT_EPISODES = 50
BATCH_EPISODES = 25
"""Episodes a :class:`BatchPolicy` plays side by side; a Ctrl-C keeps the groups already finished."""


@runtime_checkable
class Policy(Protocol):
    """What :func:`evaluate` drives.

    ``reset`` is called before every episode with the scene, the episode's parameters and its seed.
    ``act`` returns the env action, (U * 3,) integers, UV-major (polar, azimuth, distance) per UV. It
    may read the exact simulator state through ``env.core``: the planners are model-based baselines
    for which PoIs "are known as a prior" (section 3.1).
    """

    def reset(self, scene: Scene, params: SimParams, seed: int) -> None: ...

    def act(self, obs: np.ndarray, env: DisasterSimEnv) -> np.ndarray: ...


@runtime_checkable
class BatchPolicy(Protocol):
    """A :class:`Policy` that can also play many episodes at once, from observations alone.

    ``reset_batch`` starts one episode per seed; ``act_batch`` maps observations (N, 2, Z, X, Y) to
    env actions (N, U * 3), row i drawn exactly as ``act`` would in the episode of seed i."""

    def reset_batch(self, scene: Scene, params: SimParams, seeds: Sequence[int]) -> None: ...

    def act_batch(self, obs: np.ndarray, action_nvec: Sequence[int]) -> np.ndarray: ...


@dataclass(frozen=True)
class EpisodeResult:
    """Final metrics of one episode (the env's last ``info``) and, if kept, its trajectory."""

    seed: int
    zeta: float
    sigma: float
    kappa: float
    xi: float
    energy_kj: float
    collected_mbit: float
    dropped_mbit: float
    slots: int
    episode_return: float
    refused_moves: int
    trajectory_m: np.ndarray | None = field(default=None, repr=False)
    """(slots + 1, U, 3) UV positions from the start, when requested."""
    poi_collected_mbit: np.ndarray | None = field(default=None, repr=False)
    """(P,) data collected from each PoI by the end, when the trajectory is kept."""

    def to_json_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, **{name: getattr(self, name) for name in METRIC_NAMES},
                "collected_mbit": self.collected_mbit, "dropped_mbit": self.dropped_mbit,
                "slots": self.slots, "return": self.episode_return, "refused_moves": self.refused_moves}


@dataclass(frozen=True)
class MetricSummary:
    mean: float
    std: float
    """Population standard deviation (ddof 0) over the episodes: defined for a single episode too."""

    @classmethod
    def of(cls, values: list[float]) -> MetricSummary:
        array = np.asarray(values, dtype=np.float64)
        return cls(mean=float(array.mean()), std=float(array.std(ddof=0)))


@dataclass(frozen=True)
class EvalResult:
    """Every episode of one evaluation and the summaries of :data:`METRIC_NAMES`."""

    algo: str
    scene: str
    seed: int
    params: SimParams
    episodes: list[EpisodeResult]
    episodes_requested: int = 0
    """How many were asked for; more than ``len(episodes)`` when the run was interrupted (0: as many)."""

    @property
    def interrupted(self) -> bool:
        return self.episodes_requested > len(self.episodes)

    def summary(self, name: str) -> MetricSummary:
        if name not in METRIC_NAMES:
            raise KeyError(f"unknown metric {name!r}; known: {', '.join(METRIC_NAMES)}")
        return MetricSummary.of([getattr(episode, name) for episode in self.episodes])

    def means(self) -> dict[str, float]:
        """The mean over the episodes of each of :data:`MEAN_NAMES` (empty without episodes)."""
        if not self.episodes:
            return {}
        return {name: float(np.mean([getattr(episode, name) for episode in self.episodes])) for name in MEAN_NAMES}

    def to_json_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name in METRIC_NAMES:
            summary = self.summary(name)
            out[name] = {"mean": summary.mean, "std": summary.std}
        out.update({"episodes": len(self.episodes), "interrupted": self.interrupted,
                    "algo": self.algo, "scene": self.scene, "seed": self.seed,
                    "T": self.params.T, "params": self.params.resolved_dict(),
                    "per_episode": [episode.to_json_dict() for episode in self.episodes]})
        return out


PolicyFactory = Callable[[], Policy]
"""Builds a fresh policy; :func:`evaluate` calls it once and resets the policy before each episode."""


def run_episode(policy: Policy, env: DisasterSimEnv, seed: int,
                keep_trajectory: bool = False) -> EpisodeResult:
    """One whole episode (until terminated or truncated); the metrics are the last step's ``info``."""
    obs, info = env.reset(seed=seed)
    policy.reset(env.scene, env.params, seed)
    episode_return, refused, done = 0.0, 0, False
    while not done:
        action = np.asarray(policy.act(obs, env), dtype=np.int64)
        obs, reward, terminated, truncated, info = env.step(action)
        episode_return += reward
        refused += int(np.count_nonzero(info["uv_blocked"]))
        done = terminated or truncated
    trajectory = np.asarray(env.trajectory_m) if keep_trajectory else None
    collected = env.core.poi_collected_mbit[0].copy() if keep_trajectory else None
    return EpisodeResult(seed=seed, zeta=info["zeta"], sigma=info["sigma"], kappa=info["kappa"],
                         xi=info["xi"], energy_kj=info["energy_kj"], collected_mbit=info["collected_mbit"],
                         dropped_mbit=info["dropped_mbit"], slots=int(info["slot"]),
                         episode_return=float(episode_return), refused_moves=refused,
                         trajectory_m=trajectory, poi_collected_mbit=collected)


def run_batched_episodes(policy: BatchPolicy, scene: Scene, params: SimParams, seeds: Sequence[int]
                         ) -> list[EpisodeResult]:
    """One whole episode per seed, side by side; the same results as :func:`run_episode` per seed."""
    envs = BatchedDisasterSim(scene, n_envs=len(seeds), copy=False, **params.to_dict())
    obs = envs.reset(seed=seeds[0])
    policy.reset_batch(envs.scene, envs.params, seeds)
    nvec = [int(n) for n in envs.action_space.nvec]
    refused = np.zeros(len(seeds), dtype=np.int64)
    finished: dict[int, EpisodeResult] = {}
    while len(finished) < len(seeds):
        obs, _, _, _, info = envs.step(np.asarray(policy.act_batch(obs, nvec), dtype=np.int64))
        refused += info.refused_moves
        for episode in info.finished:
            row = episode.env_index
            finished.setdefault(row, EpisodeResult(
                seed=int(seeds[row]), zeta=episode.zeta, sigma=episode.sigma, kappa=episode.kappa, xi=episode.xi,
                energy_kj=episode.energy_kj, collected_mbit=episode.collected_mbit,
                dropped_mbit=episode.dropped_mbit, slots=episode.episode_length,
                episode_return=episode.episode_return, refused_moves=int(refused[row])))
    return [finished[row] for row in range(len(seeds))]


def evaluate(policy_factory: PolicyFactory, scene: str | Path | Scene, episodes: int = DEFAULT_EPISODES,
             seed: int = 0, params: Mapping[str, Any] | None = None, progress: bool = True,
             algo: str = "custom", keep_first_trajectory: bool = False) -> EvalResult:
    """Run ``episodes`` whole episodes of ``scene`` (T from the scene, or from ``params``).

    params: :class:`SimParams` overrides on top of the scene's. ``progress`` draws a tqdm bar on
    stderr. ``keep_first_trajectory`` keeps episode 0's positions for rendering. A KeyboardInterrupt
    after the first episode ends the run with the episodes finished so far (``result.interrupted``).
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    env = DisasterSimEnv(scene, **dict(params or {}))
    policy = policy_factory()
    results = []
    bar = tqdm(range(episodes), desc=f"eval {algo} on {env.scene.name}", unit="episode", file=sys.stderr,
               disable=not progress, leave=False)
    try:
        if isinstance(policy, BatchPolicy) and not keep_first_trajectory:
            for first in range(0, episodes, BATCH_EPISODES):
                group = list(range(seed + first, seed + min(first + BATCH_EPISODES, episodes)))
                results.extend(run_batched_episodes(policy, env.scene, env.params, group))
                bar.update(len(group))
                bar.set_postfix(xi=f"{np.mean([r.xi for r in results]):.4g}")
        else:
            for i in bar:
                results.append(run_episode(policy, env, seed + i, keep_trajectory=keep_first_trajectory and i == 0))
                bar.set_postfix(xi=f"{np.mean([r.xi for r in results]):.4g}")
    except KeyboardInterrupt:
        if not results:
            raise
    finally:
        bar.close()
        env.close()
    return EvalResult(algo=algo, scene=env.scene.name, seed=seed, params=env.params, episodes=results,
                      episodes_requested=episodes)
