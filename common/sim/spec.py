"""What every component of a run must know of the env, derived once from the scene and its parameters.

Learner, replay, actors and the wire schemas read shapes from one :class:`EnvSpec` instead of building a
throwaway env to learn them (as Gymnasium's ``EnvSpec`` and Acme's ``EnvironmentSpec`` do).
"""

from __future__ import annotations

from dataclasses import dataclass

from disastervc.common.sim.observation import grid_shape
from disastervc.common.sim.params import SimParams
from disastervc.common.sim.scene import Scene

ACTION_PARTS = ("polar", "azimuth", "distance")
"""The three discrete choices of one UV per slot (section 5.1); an action row holds them per UV."""


@dataclass(frozen=True)
class EnvSpec:
    """Shapes of one env of ``scene`` under ``params``: observation (2, Z, X, Y), UVs and action sizes."""

    obs_shape: tuple[int, int, int, int]
    """One env's observation: channel 0 obstacles and PoI data, channel 1 the UVs (section 5.1)."""
    n_uvs: int
    action_dims: tuple[int, int, int]
    """(n_polar, n_azimuth, n_distance): the choices of one UV."""

    @property
    def n_action_components(self) -> int:
        """Integers in one env's action row: U x 3 (polar, azimuth, distance per UV)."""
        return self.n_uvs * len(ACTION_PARTS)

    @classmethod
    def of(cls, scene: Scene, params: SimParams) -> EnvSpec:
        """The spec of ``scene`` under ``params``, without building an env."""
        return cls(obs_shape=(2, *grid_shape(scene.workzone_m)), n_uvs=scene.n_uvs,
                   action_dims=(params.n_polar, params.n_azimuth, params.n_distance))
