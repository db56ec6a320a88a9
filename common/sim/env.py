"""DisasterSim as a Gymnasium environment."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from disastervc.common.sim.core import EpisodeMetrics, SimCore, SlotResult
from disastervc.common.sim.observation import channel_high
from disastervc.common.sim.scene import Scene, load_scene

DEFAULT_SCENE = "city-earthquake"


def observation_space_for(core: SimCore) -> spaces.Box:
    """Per-channel bounds (:func:`~disastervc.common.sim.observation.channel_high`) over the grid."""
    high = np.empty(core.observation.shape, dtype=np.float32)
    high[0], high[1] = channel_high(core.scene)
    return spaces.Box(low=np.zeros_like(high), high=high, dtype=np.float32)


def action_space_for(core: SimCore) -> spaces.MultiDiscrete:
    p = core.params
    return spaces.MultiDiscrete(np.array([p.n_polar, p.n_azimuth, p.n_distance] * core.n_uvs, dtype=np.int64))


def info_from(core: SimCore, metrics: EpisodeMetrics, row: int, slot: SlotResult | None) -> dict[str, Any]:
    """The ``info`` dict of env ``row``: running metrics, per-UV energy and, after a step, eq 9's terms."""
    info: dict[str, Any] = {
        "zeta": float(metrics.zeta[row]),
        "sigma": float(metrics.sigma[row]),
        "kappa": float(metrics.kappa[row]),
        "xi": float(metrics.xi[row]),
        "energy_kj": float(metrics.energy_kj[row]),
        "collected_mbit": float(metrics.collected_mbit[row]),
        "dropped_mbit": float(metrics.dropped_mbit[row]),
        "uv_energy_used_kj": core.uv_energy_used_kj[row].copy(),
        "uv_energy_remaining_kj": core.uv_energy_kj[row].copy(),
        "uv_position_m": core.uv_position_m[row].copy(),
        "slot": int(core.slot[row]),
    }
    if slot is not None:  # a SlotResult's arrays are new each step and never written again: rows, not copies
        info.update({
            "reward_efficiency": float(slot.reward_efficiency[row]),
            "reward_penalty": float(slot.reward_penalty[row]),
            "uv_collected_mbit": slot.collected_mbit[row],
            "uv_dropped_mbit": slot.dropped_mbit[row],
            "uv_slot_energy_kj": slot.energy_kj[row],
            "uv_blocked": slot.blocked[row],
            "uv_newly_depleted": slot.newly_depleted[row],
        })
    return info


class DisasterSimEnv(gym.Env):
    """UVs collecting data from PoIs in a 3D disaster workzone (section 3 of the DRL-DisasterVC(3D) paper).

    ## Description
    U unmanned vehicles start in a workzone with obstacles (standing and collapsed buildings, ruins)
    and P PoIs holding data. Each of T slots of tau seconds a UV first moves in a straight line (tau_m =
    l / speed), then collects for tau_c = tau - tau_m from its serviced set P_t^u, round robin (eq 3),
    over the LoS/NLoS channel of eq 2: the up to ``n_serviced`` nearest PoIs that still hold data and
    lie within ``service_radius_m`` of it (3D distance; by default the LoS range at snr0, 55.3 m with
    the paper's channel: see :func:`~disastervc.common.sim.params.los_range_at_snr0_m`), each for
    tau_c / |P_t^u|. A link of the set below snr0 collects nothing and counts min(remaining, rate *
    share) as dropped (the data stays at the PoI); a PoI beyond the radius is neither collected nor
    dropped. It spends beta1 kJ per metre and beta2 kJ per second of collection (section 3.1.3) from an
    energy budget e0. A radius at least the workzone's diagonal gives the first reading of the serviced
    set (the nearest PoIs wherever they are), under which sigma is near 1 for every policy.

    ## Action space
    ``MultiDiscrete([n_polar, n_azimuth, n_distance] * U)``, UV-major: per UV a polar index (angle
    linspace(0, pi, n_polar), 0 = straight up), an azimuth index (-pi + 2 pi k / n_azimuth, 0 along +x,
    pi/2 along +y) and a distance index (linspace(0, l_max_m, n_distance), 0 hovers). Defaults 5 x 8 x 5
    with l_max_m = 100 m.

    ## Observation space
    ``Box(0, high, (2, Z, X, Y), float32)``: 20 m cubes, (2, 10, 50, 50) for the 1000 x 1000 x 200 m
    workzone. Channel 0: obstacles 2.0, plus the marker 2^-u of every UV u in the cube (UV 0 adds 1.0,
    UV 1 0.5, UV 2 0.25, ...; markers of UVs sharing a cube add up and stay readable from the binary
    digits, exactly in float32 for up to 23 UVs), so swapping two UVs changes the observation. Channel
    1: UV remaining energy / e0 at the UV's cube, plus PoI remaining data / initial data, summed per
    cube. ``high`` per channel from :func:`~disastervc.common.sim.observation.channel_high`. See
    :mod:`disastervc.common.sim.observation`.

    The move table has ``n_polar * n_azimuth * n_distance`` rows (200 by default) but fewer distinct
    moves (105 by default: every distance-0 row hovers and the straight-up and straight-down rows
    repeat over the azimuths); :func:`~disastervc.common.sim.physics.canonical_moves` maps each row to
    the first row with the same displacement, for policies that want to use it.

    ## Rewards
    Eq 9: r_t = (1/U sum_u d_t^u / e_t^u * (1 - d_t-^u / (d_t^u + d_t-^u))) * kappa_t - rho_t, with data
    in Mbit, energy in kJ, kappa_t the running Jain index (eq 6) and rho_t = ``penalty`` times the
    number of refused moves and newly depleted UVs. A UV that spent no energy or moved no data adds 0.
    Both terms are in ``info`` (``reward_efficiency``, ``reward_penalty``). No scaling or clipping.

    ## Starting state
    Every UV at its scene start position with e0 kJ, every PoI full. The dynamics have no randomness,
    so every seed gives the same episode; ``seed`` still seeds ``self.np_random`` for wrappers.

    ## Episode end
    ``terminated`` when every UV is depleted (nothing more can happen: a true end); ``truncated`` when T
    slots have passed (the task deadline is not part of the observation, so learners should bootstrap).

    ## Info
    Every step: ``zeta``, ``sigma``, ``kappa``, ``xi`` (eqs 4-7, running), ``energy_kj``,
    ``collected_mbit``, ``dropped_mbit``, per-UV ``uv_energy_used_kj`` / ``uv_energy_remaining_kj`` /
    ``uv_position_m``, ``slot``, and after a step the reward terms and per-UV slot quantities. On the
    final step the running values are the final ones.

    ## Arguments
    ``gymnasium.make("disastervc/DisasterSim-v0", scene="city-earthquake", **params)``: ``scene`` is a
    bundled scene name, a path to a scene file, or a :class:`Scene`; every other keyword is a field of
    :class:`~disastervc.common.sim.params.SimParams` and overrides the scene's ``params``.

    ## Version history
    v0: the paper's model as specified in the project's DisasterSim issue. Second reading (same id):
    the serviced set is limited to ``service_radius_m`` (the LoS range at snr0 by default) and UVs
    carry distinct markers in channel 0.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}
    observation_space: spaces.Box
    action_space: spaces.MultiDiscrete

    def __init__(self, scene: str | Path | Scene = DEFAULT_SCENE, render_mode: str | None = None,
                 **params: Any) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.scene = load_scene(scene)
        self.params = self.scene.sim_params(**params)
        self.render_mode = render_mode
        self._core = SimCore(self.scene, self.params, n_envs=1)
        self.observation_space = observation_space_for(self._core)
        self.action_space = action_space_for(self._core)
        self._action_high = self.action_space.nvec.copy()
        self._obs = np.zeros((1, *self._core.observation.shape), dtype=np.float32)
        self.trajectory_m: list[np.ndarray] = []

    @property
    def core(self) -> SimCore:
        return self._core

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._core.reset(np.ones(1, dtype=bool))
        self.trajectory_m = [self._core.uv_position_m[0].copy()]
        return self._observe(), info_from(self._core, self._core.metrics(), 0, None)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        flat = np.asarray(action, dtype=np.int64).reshape(-1)
        # what action_space.contains checks, without its per-call overhead
        if flat.shape != self._action_high.shape or ((flat < 0) | (flat >= self._action_high)).any():
            raise ValueError(f"action {np.asarray(action).tolist()} is outside {self.action_space}")
        slot = self._core.step(flat.reshape(1, self._core.n_uvs, 3))
        self.trajectory_m.append(self._core.uv_position_m[0].copy())
        info = info_from(self._core, self._core.metrics(), 0, slot)
        return (self._observe(), float(slot.reward[0]), bool(slot.terminated[0]), bool(slot.truncated[0]),
                info)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        from disastervc.common.sim.render import top_view_rgb

        return top_view_rgb(self.scene, np.asarray(self.trajectory_m), self._core.poi_collected_mbit[0])

    def _observe(self) -> np.ndarray:
        self._core.write_observation(self._obs)
        return self._obs[0].copy()
