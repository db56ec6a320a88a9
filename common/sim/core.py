"""The state and slot update of N DisasterSim episodes of one scene, stepped together.

Both the Gymnasium env (N = 1) and the batched env for actors use this one implementation, so the
physics exists once. Quantities are Mbit, kJ, metres and seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from disastervc.common.sim import physics
from disastervc.common.sim.observation import ObservationWriter
from disastervc.common.sim.params import SimParams
from disastervc.common.sim.scene import Scene

ENERGY_TOLERANCE_KJ = 1e-9


@dataclass
class SlotResult:
    """What one slot did in each of N envs (arrays with leading axis N)."""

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


@dataclass
class EpisodeMetrics:
    """Running or final metrics of N episodes, eqs 4-7 (arrays with leading axis N)."""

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

    def action_index(self, actions: np.ndarray) -> np.ndarray:
        """(N, U, 3) (polar, azimuth, distance) indices -> (N, U) rows of the move table."""
        p = self.params
        return (actions[..., 0] * p.n_azimuth + actions[..., 1]) * p.n_distance + actions[..., 2]

    def step(self, actions: np.ndarray) -> SlotResult:
        """One slot for every env: move, then collect (section 3.1), then score (eq 9).

        actions: (N, U, 3) integer indices. A move leaving the workzone or crossing an obstacle is not
        made (the UV hovers, collects the whole slot, and is penalised). A UV that cannot pay for its
        slot is depleted: it stays, collects nothing more, and is penalised once.
        """
        p = self.params
        move = self.action_index(actions)
        target = self.uv_position_m + self.move_displacement_m[move]
        length = self.move_length_m[move]
        refused = ~physics.inside_workzone(target, self.scene.workzone_m) | physics.segment_hits_boxes(
            self.uv_position_m, target, self.scene.obstacle_min_m, self.scene.obstacle_max_m)
        blocked = refused & (length > 0.0) & ~self.uv_depleted
        flown_m = np.where(refused, 0.0, length)
        collect_s = p.tau_s - flown_m / p.speed_mps
        cost_kj = p.beta1_kj_per_m * flown_m + p.beta2_kj_per_s * collect_s
        newly_depleted = ~self.uv_depleted & (self.uv_energy_kj + ENERGY_TOLERANCE_KJ < cost_kj)
        self.uv_depleted |= newly_depleted
        active = ~self.uv_depleted
        spent_kj = np.where(active, cost_kj, 0.0)
        self.uv_energy_kj -= spent_kj
        self.uv_energy_used_kj += spent_kj
        moves = active & ~refused
        self.uv_position_m[moves] = target[moves]

        collected = np.zeros((self.n_envs, self.n_uvs))
        dropped = np.zeros((self.n_envs, self.n_uvs))
        for uv in range(self.n_uvs):  # index order: an earlier UV empties a shared PoI first
            collected[:, uv], dropped[:, uv], _ = physics.collect_one_uv(
                self.uv_position_m[:, uv], collect_s[:, uv], active[:, uv], self.scene.poi_position_m,
                self.poi_remaining_mbit, self.poi_collected_mbit, self.poi_dropped_mbit, p)

        kappa_t = physics.jain_index(self.poi_collected_mbit / self.scene.poi_data_mbit)
        efficiency = self._efficiency_term(collected, dropped, spent_kj) * kappa_t
        penalty = p.penalty * (blocked.sum(axis=1) + newly_depleted.sum(axis=1))
        self.slot += 1
        terminated = self.uv_depleted.all(axis=1)
        truncated = (self.slot >= p.T) & ~terminated
        return SlotResult(reward=efficiency - penalty, reward_efficiency=efficiency, reward_penalty=penalty,
                          collected_mbit=collected, dropped_mbit=dropped, energy_kj=spent_kj, blocked=blocked,
                          newly_depleted=newly_depleted, terminated=terminated, truncated=truncated)

    @staticmethod
    def _efficiency_term(collected: np.ndarray, dropped: np.ndarray, energy: np.ndarray) -> np.ndarray:
        """(1/U) sum_u d_t^u / e_t^u * (1 - d_t-^u / (d_t^u + d_t-^u)) of eq 9; a UV that spent no
        energy or moved no data contributes 0."""
        moved = collected + dropped
        with np.errstate(invalid="ignore", divide="ignore"):
            per_uv = np.where((energy > 0) & (moved > 0),
                              collected / np.where(energy > 0, energy, 1.0)
                              * (1.0 - dropped / np.where(moved > 0, moved, 1.0)), 0.0)
        return per_uv.mean(axis=1)

    def metrics(self) -> EpisodeMetrics:
        """Eqs 4-7 on the episode so far: zeta, sigma, kappa (Jain over collected fractions), xi."""
        collected = self.poi_collected_mbit.sum(axis=1)
        dropped = self.poi_dropped_mbit.sum(axis=1)
        moved = collected + dropped
        energy = self.uv_energy_used_kj.sum(axis=1)
        zeta = collected / self.total_data_mbit
        sigma = np.divide(dropped, moved, out=np.zeros_like(moved), where=moved > 0)
        kappa = physics.jain_index(self.poi_collected_mbit / self.scene.poi_data_mbit)
        numerator = zeta * self.total_data_mbit * (1.0 - sigma) * kappa
        xi = np.divide(numerator, energy, out=np.zeros_like(energy), where=energy > 0)
        return EpisodeMetrics(zeta=zeta, sigma=sigma, kappa=kappa, xi=xi, energy_kj=energy,
                              collected_mbit=collected, dropped_mbit=dropped)

    def write_observation(self, out: np.ndarray) -> None:
        self.observation.write(out, self.uv_position_m, self.uv_energy_kj / self.params.e0_kj,
                               self.poi_remaining_mbit)
