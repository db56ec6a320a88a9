"""N DisasterSim episodes of one scene stepped in one call, with autoreset, for actors.

:class:`BatchedDisasterSim` is a thin shell over :class:`~disastervc.common.sim.core.SimCore` with
``n_envs = N``: the same physics as :class:`~disastervc.common.sim.env.DisasterSimEnv`, so N batched
envs give exactly the trajectories of N separate envs. It is not a ``gymnasium.vector.VectorEnv``
(that API costs a dict of per-env infos every step); its step returns arrays and a small
:class:`BatchStepInfo`.

Autoreset ("same step" mode): an env whose episode ended (terminated or truncated) in ``step`` is
reset inside that step. The reward / terminated / truncated returned for it are those of its last
slot, the observation is the first one of its new episode, and its final metrics (eqs 4-7) are in
``info.finished``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

from disastervc.common.sim.core import EpisodeMetrics, SimCore
from disastervc.common.sim.env import DEFAULT_SCENE, action_space_for, observation_space_for
from disastervc.common.sim.scene import Scene, load_scene
from disastervc.common.sim.spec import EnvSpec


@dataclass(frozen=True)
class FinishedEpisode:
    """Final metrics of one episode that ended in the last ``step`` (eqs 4-7 of the paper)."""

    env_index: int
    """Row of the batch the episode ran in."""
    zeta: float
    """Data collection ratio, eq 4."""
    sigma: float
    """Data loss ratio, eq 5."""
    kappa: float
    """Geographical fairness (Jain index over the collected fractions), eq 6."""
    xi: float
    """Energy efficiency, eq 7, Mbit per kJ."""
    energy_kj: float
    collected_mbit: float
    dropped_mbit: float
    episode_return: float
    """Undiscounted sum of the eq 9 rewards of the episode."""
    episode_length: int
    """Slots played."""
    terminated: bool
    """True if every UV was depleted, False if the T slots ran out (truncation)."""


@dataclass
class BatchStepInfo:
    """What ``step`` returns beside the arrays. Arrays have leading axis N."""

    reward_efficiency: np.ndarray
    """(N,) the efficiency term of eq 9 (times kappa_t) of the slot just played."""
    reward_penalty: np.ndarray
    """(N,) rho_t of eq 9 of the slot just played."""
    slot: np.ndarray
    """(N,) slot index of the returned observation (0 for envs that were just reset)."""
    finished: list[FinishedEpisode] = field(default_factory=list)
    """Episodes that ended in this step, in env order."""
    truncated_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """(K,) rows whose episode was truncated (T slots) in this step."""
    final_data_distance_m: np.ndarray | None = None
    """(N, U) each UV's distance to the nearest PoI still holding data after the slot, before any reset
    (so for the envs that ended, in their final state); only from ``step(..., distances=True)``."""
    truncated_obs: np.ndarray | None = None
    """(K, 2, Z, X, Y) float32: those rows' final observations, from before their reset (a learner
    bootstraps from them: truncation is not part of the state). None when K = 0."""
    refused_moves: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """(N,) how many UVs' moves were refused (obstacle or workzone edge) in the slot just played."""


class BatchedDisasterSim:
    """N envs of ``scene`` under ``scene.sim_params(**params)``, stepped together.

    ``reset(seed) -> obs (N, 2, Z, X, Y) float32``;
    ``step(actions (N, U*3) or (N, U, 3) int) -> (obs, rewards (N,), terminated (N,), truncated (N,),
    BatchStepInfo)``. Observations are written into one preallocated buffer; with ``copy=False`` the
    buffer itself is returned (it is overwritten by the next ``reset``/``step``, and must be treated as
    read-only: the next step updates only the cubes that changed), otherwise a copy.
    The dynamics have no randomness, so ``seed`` only seeds ``np_random`` and the action space.
    """

    def __init__(self, scene: str | Path | Scene = DEFAULT_SCENE, n_envs: int = 1, copy: bool = True,
                 **params: Any) -> None:
        if isinstance(n_envs, bool) or not isinstance(n_envs, int | np.integer) or n_envs < 1:
            raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
        self.scene = load_scene(scene)
        self.params = self.scene.sim_params(**params)
        self.n_envs = int(n_envs)
        self.copy = copy
        self._core = SimCore(self.scene, self.params, n_envs=self.n_envs)
        self.env_spec = EnvSpec.of(self.scene, self.params)
        """Shapes of one env (observation, UVs, action sizes), as every other component of a run reads them."""
        self.observation_space: spaces.Box = observation_space_for(self._core)
        self.action_space: spaces.MultiDiscrete = action_space_for(self._core)
        self._obs = np.zeros((self.n_envs, *self.obs_shape), dtype=np.float32)
        self._action_high = np.array(self.action_dims, dtype=np.int64)
        self._episode_return = np.zeros(self.n_envs)
        self._episode_length = np.zeros(self.n_envs, dtype=np.int64)
        self.np_random = np.random.default_rng()

    @property
    def core(self) -> SimCore:
        return self._core

    @property
    def n_uvs(self) -> int:
        return self.env_spec.n_uvs

    @property
    def action_dims(self) -> tuple[int, int, int]:
        """(n_polar, n_azimuth, n_distance): the choices of one UV."""
        return self.env_spec.action_dims

    @property
    def obs_shape(self) -> tuple[int, int, int, int]:
        """Shape of one env's observation, (2, Z, X, Y)."""
        return self.env_spec.obs_shape

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Every env back to its start state; returns the first observations (N, 2, Z, X, Y)."""
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
            self.action_space.seed(seed)
        self._core.reset(np.ones(self.n_envs, dtype=bool))
        self._episode_return[:] = 0.0
        self._episode_length[:] = 0
        return self._observe()

    def step(self, actions: np.ndarray, distances: bool = False
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, BatchStepInfo]:
        """One slot in every env, then autoreset of the envs whose episode ended (module docstring).
        ``distances``: also fill ``info.final_data_distance_m`` (a learner's shaping asks for it)."""
        triples = self._check_actions(actions)
        slot = self._core.step(triples)
        final_distance = self._core.data_distance_m() if distances else None
        self._episode_return += slot.reward
        self._episode_length += 1
        done = slot.terminated | slot.truncated
        finished: list[FinishedEpisode] = []
        truncated_rows, truncated_obs = self._final_observations(slot.truncated) if slot.truncated.any() else (
            np.zeros(0, dtype=np.int64), None)  # before the reset below overwrites those states
        if done.any():
            finished = self._finished_episodes(done, self._core.metrics(), slot.terminated)
            self._core.reset(done)
            self._episode_return[done] = 0.0
            self._episode_length[done] = 0
        info = BatchStepInfo(reward_efficiency=slot.reward_efficiency, reward_penalty=slot.reward_penalty,
                             slot=self._core.slot.copy(), finished=finished, truncated_rows=truncated_rows,
                             final_data_distance_m=final_distance, truncated_obs=truncated_obs,
                             refused_moves=np.add.reduce(slot.blocked, axis=1))
        return self._observe(), slot.reward, slot.terminated, slot.truncated, info

    def sample_actions(self) -> np.ndarray:
        """(N, U*3) uniformly random actions from ``np_random``."""
        return self.np_random.integers(0, np.tile(self._action_high, self.n_uvs),
                                       size=(self.n_envs, 3 * self.n_uvs))

    def data_distance_m(self) -> np.ndarray:
        """(N, U) each UV's distance to the nearest PoI still holding data, in the current states."""
        return self._core.data_distance_m()

    def metrics(self) -> EpisodeMetrics:
        """Running metrics (eqs 4-7) of the N current episodes."""
        return self._core.metrics()

    def _check_actions(self, actions: np.ndarray) -> np.ndarray:
        triples = np.asarray(actions)
        if triples.shape not in ((self.n_envs, 3 * self.n_uvs), (self.n_envs, self.n_uvs, 3)):
            raise ValueError(f"actions must have shape ({self.n_envs}, {3 * self.n_uvs}) or "
                             f"({self.n_envs}, {self.n_uvs}, 3), got {triples.shape}")
        if not np.issubdtype(triples.dtype, np.integer):
            raise ValueError(f"actions must be integers, got dtype {triples.dtype}")
        triples = triples.reshape(self.n_envs, self.n_uvs, 3)
        bad = (triples < 0) | (triples >= self._action_high)
        if bad.any():
            row = int(np.flatnonzero(bad.any(axis=(1, 2)))[0])
            raise ValueError(f"actions[{row}] = {triples[row].reshape(-1).tolist()} is outside "
                             f"{self.action_space}")
        return triples

    def _finished_episodes(self, done: np.ndarray, metrics: EpisodeMetrics,
                           terminated: np.ndarray) -> list[FinishedEpisode]:
        return [FinishedEpisode(
            env_index=int(row), zeta=float(metrics.zeta[row]), sigma=float(metrics.sigma[row]),
            kappa=float(metrics.kappa[row]), xi=float(metrics.xi[row]),
            energy_kj=float(metrics.energy_kj[row]),
            collected_mbit=float(metrics.collected_mbit[row]), dropped_mbit=float(metrics.dropped_mbit[row]),
            episode_return=float(self._episode_return[row]), episode_length=int(self._episode_length[row]),
            terminated=bool(terminated[row]),
        ) for row in np.flatnonzero(done)]

    def _final_observations(self, rows_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the observations of the rows ``rows_mask`` selects, from before their reset: the
        batch's buffer is brought up to the slot's state (an incremental write, where writing those rows
        afresh would fill a whole grid per row), and ``step`` writes it again after the reset."""
        rows = np.flatnonzero(rows_mask)
        self._core.write_observation(self._obs)
        return rows, self._obs[rows]

    def _observe(self) -> np.ndarray:
        self._core.write_observation(self._obs)
        return self._obs.copy() if self.copy else self._obs
