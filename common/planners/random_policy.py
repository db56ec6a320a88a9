"""Random: the baseline of section 6.3 where "UVs choose actions a_t from A randomly"."""

from __future__ import annotations

import numpy as np

from disastervc.common.sim.env import DisasterSimEnv, action_space_for
from disastervc.common.sim.params import SimParams
from disastervc.common.sim.scene import Scene


class RandomPolicy:
    """Uniform over the MultiDiscrete action space, from a numpy Generator seeded at :meth:`reset`
    (the same seed gives the same actions)."""

    def __init__(self) -> None:
        self._rng: np.random.Generator | None = None
        self._nvec: np.ndarray | None = None

    def reset(self, scene: Scene, params: SimParams, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self._nvec = np.array([params.n_polar, params.n_azimuth, params.n_distance] * scene.n_uvs,
                              dtype=np.int64)

    def act(self, obs: np.ndarray, env: DisasterSimEnv) -> np.ndarray:
        del obs
        if self._rng is None or self._nvec is None:
            raise RuntimeError("RandomPolicy.act called before reset")
        if not np.array_equal(self._nvec, action_space_for(env.core).nvec):
            raise ValueError(f"RandomPolicy was reset for action sizes {self._nvec.tolist()}, "
                             f"the env has {action_space_for(env.core).nvec.tolist()}")
        return self._rng.integers(0, self._nvec, dtype=np.int64)
