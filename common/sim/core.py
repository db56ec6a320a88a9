"""The state and slot update of N DisasterSim episodes of one scene, stepped together.

Both the Gymnasium env (N = 1) and the batched env for actors use this one implementation, so the
physics exists once. Quantities are Mbit, kJ, metres and seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from disastervc.common.sim import kernels, physics
from disastervc.common.sim.observation import ObservationWriter
from disastervc.common.sim.params import SimParams
from disastervc.common.sim.scene import Scene

ENERGY_TOLERANCE_KJ = kernels.ENERGY_TOLERANCE_KJ


@dataclass
class SlotResult:
    """What one slot did in each of N envs (arrays with leading axis N), in arrays new to each step that
    the simulator never writes again, so callers may keep them."""

    reward: np.ndarray  # (N,) eq 9
    reward_efficiency: np.ndarray  # (N,) the bracketed term of eq 9 times kappa_t
    reward_penalty: np.ndarray  # (N,) rho_t
    collected_mbit: np.ndarray  # (N, U) d_t^u
    dropped_mbit: np.ndarray  # (N, U) d_{t-}^u
    energy_kj: np.ndarray  # (N, U) e_t^u
    blocked: np.ndarray  # (N, U) bool: move refused (obstacle or workzone edge)
    newly_depleted: np.ndarray  # (N, U) bool
    terminated: np.ndarray  # (N,) every UV depleted
    truncated: np.ndarray  # (N,) T slots reached


PAPER_METRICS = ("zeta", "sigma", "kappa", "xi")
"""The paper's four metrics: data collection ratio (eq 4), dropout ratio (eq 5), geographical fairness
(eq 6), energy efficiency (eq 7). The one vocabulary of metric names, with the two below."""
METRIC_NAMES = (*PAPER_METRICS, "energy_kj")
""":data:`PAPER_METRICS` and e_T, the energy all UVs used (kJ): what an evaluation reports, in report order."""
EPISODE_METRIC_NAMES = (*METRIC_NAMES, "episode_return")
""":data:`METRIC_NAMES` and the undiscounted sum of eq 9's rewards: what is averaged over episodes (the
trainers' episode curves and evaluation means)."""


@dataclass
class EpisodeMetrics:
    """Running or final metrics of N episodes, eqs 4-7 (arrays with leading axis N); the names of what is
    reported are :data:`METRIC_NAMES`."""

    zeta: np.ndarray
    sigma: np.ndarray
    kappa: np.ndarray
    xi: np.ndarray
    energy_kj: np.ndarray
    collected_mbit: np.ndarray
    dropped_mbit: np.ndarray


class SimCore:
    """N episodes of ``scene`` under ``params``; ``step`` advances all of them by one slot."""

    def __init__(self, scene: Scene, params: SimParams, n_envs: int = 1) -> None:
        if n_envs < 1:
            raise ValueError(f"n_envs must be at least 1, got {n_envs}")
        self.scene = scene
        self.params = params
        self.n_envs = n_envs
        self.n_uvs = scene.n_uvs
        self.n_pois = scene.n_pois
        self.move_displacement_m, self.move_length_m = physics.move_table(params)
        self.observation = ObservationWriter(scene)
        self.total_data_mbit = float(scene.poi_data_mbit.sum())
        shape_nu = (n_envs, self.n_uvs)
        shape_np = (n_envs, self.n_pois)
        self.uv_position_m = np.zeros((*shape_nu, 3))
        self.uv_energy_kj = np.zeros(shape_nu)
        self.uv_energy_used_kj = np.zeros(shape_nu)
        self.uv_depleted = np.zeros(shape_nu, dtype=bool)
        self.poi_remaining_mbit = np.zeros(shape_np)
        self.poi_collected_mbit = np.zeros(shape_np)
        self.poi_dropped_mbit = np.zeros(shape_np)
        self.slot = np.zeros(n_envs, dtype=np.int64)
        self._action_weights = np.array([params.n_azimuth * params.n_distance, params.n_distance, 1])
        # a move goes at most l_max_m along an axis; the 1 m margin covers the rounding of start + move
        obstacles = physics.ObstacleColumns.build(scene.obstacle_min_m, scene.obstacle_max_m, scene.workzone_m,
                                                  float(self.move_length_m.max()) + 1.0)
        self._poi_axes_m = np.ascontiguousarray(scene.poi_position_m.T)
        # what kernels.step_envs reads besides the state, in its order
        self._fixed = (self._action_weights, self.move_displacement_m, self.move_length_m,
                       np.ascontiguousarray(scene.workzone_m, dtype=np.float64), obstacles.box_min, obstacles.box_max,
                       obstacles.column_m, obstacles.last, obstacles.boxes,
                       np.ascontiguousarray(scene.poi_position_m, dtype=np.float64),
                       np.ascontiguousarray(scene.poi_data_mbit, dtype=np.float64))
        self._constants = (physics.slot_constants(params), physics.channel_constants(params))
        self._kappa = np.zeros(n_envs)  # eq 6 on the current state: step computes it for eq 9 anyway
        self.reset(np.ones(n_envs, dtype=bool))

    def reset(self, which: np.ndarray) -> None:
        """Put the envs selected by the bool mask ``which`` (N,) back at the start state."""
        self.uv_position_m[which] = self.scene.uv_start_m
        self.uv_energy_kj[which] = self.params.e0_kj
        self.uv_energy_used_kj[which] = 0.0
        self.uv_depleted[which] = False
        self.poi_remaining_mbit[which] = self.scene.poi_data_mbit
        self.poi_collected_mbit[which] = 0.0
        self.poi_dropped_mbit[which] = 0.0
        self.slot[which] = 0
        self._kappa = np.where(which, 0.0, self._kappa)  # a new array: metrics() handed out the old one

    def action_index(self, actions: np.ndarray) -> np.ndarray:
        """(N, U, 3) (polar, azimuth, distance) indices -> (N, U) rows of the move table."""
        return actions @ self._action_weights  # (polar * n_azimuth + azimuth) * n_distance + distance

    def step(self, actions: np.ndarray) -> SlotResult:
        """One slot for every env: move, then collect (section 3.1), then score (eq 9).

        actions: (N, U, 3) integer indices. A move leaving the workzone or crossing an obstacle is not
        made (the UV hovers, collects the whole slot, and is penalised). A UV that cannot pay for its
        slot is depleted: it stays, collects nothing more, and is penalised once.
        """
        shape_nu = (self.n_envs, self.n_uvs)
        rows = [np.empty(self.n_envs) for _ in range(3)]
        per_uv = [np.empty(shape_nu) for _ in range(3)]
        flags = [np.empty(shape_nu, dtype=bool) for _ in range(2)]
        ends = [np.empty(self.n_envs, dtype=bool) for _ in range(2)]
        self._kappa = kappa_t = np.empty(self.n_envs)  # a new array: metrics() handed out the old one
        triples = np.ascontiguousarray(actions, dtype=np.int64)  # one array type: one compiled kernel
        kernels.step_envs(triples, *self._fixed, self.uv_position_m, self.uv_energy_kj, self.uv_energy_used_kj,
                          self.uv_depleted, self.poi_remaining_mbit, self.poi_collected_mbit, self.poi_dropped_mbit,
                          self.slot, *self._constants, *rows, *per_uv, *flags, *ends, kappa_t)
        reward, efficiency, penalty = rows
        collected, dropped, spent_kj = per_uv
        return SlotResult(reward=reward, reward_efficiency=efficiency, reward_penalty=penalty,
                          collected_mbit=collected, dropped_mbit=dropped, energy_kj=spent_kj, blocked=flags[0],
                          newly_depleted=flags[1], terminated=ends[0], truncated=ends[1])

    def metrics(self) -> EpisodeMetrics:
        """Eqs 4-7 on the episode so far: zeta, sigma, kappa (Jain over collected fractions), xi.

        kappa is the one ``step`` computed for eq 9 (``reset`` zeroes it), so code that writes into
        ``poi_collected_mbit`` directly gets the kappa of the last step."""
        collected, dropped, energy, zeta, sigma, xi = (np.empty(self.n_envs) for _ in range(6))
        kappa = self._kappa
        kernels.episode_metrics(self.poi_collected_mbit, self.poi_dropped_mbit, self.uv_energy_used_kj,
                                self.total_data_mbit, kappa, collected, dropped, energy, zeta, sigma, xi)
        return EpisodeMetrics(zeta=zeta, sigma=sigma, kappa=kappa, xi=xi, energy_kj=energy,
                              collected_mbit=collected, dropped_mbit=dropped)

    def data_distance_m(self) -> np.ndarray:
        """(N, U) distance from each UV to the nearest PoI still holding data (0 once none does)."""
        return physics.nearest_data_distance_m(self.uv_position_m, self._poi_axes_m, self.poi_remaining_mbit > 0.0)

    def write_observation(self, out: np.ndarray) -> None:
        self.observation.write(out, self.uv_position_m, self.uv_energy_kj / self.params.e0_kj,
                               self.poi_remaining_mbit)
