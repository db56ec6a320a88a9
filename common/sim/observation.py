"""The paper's state s_t = (S_1, S_2) as a float32 voxel grid (section 3.2, "State Space").

The workzone is cut into cubes of ``CUBE_M`` metres; the default 1000 x 1000 x 200 m workzone gives
the paper's 50 x 50 x 10 cubes. Array layout is (channel, z, x, y):

========  ==========================================================================================
channel   value in a cube
========  ==========================================================================================
0 (S_1)   ``OBSTACLE_VALUE`` (0.5) if any obstacle overlaps the cube, plus ``UV_VALUE`` (1.0) for every
          UV in it. So 0.5 = obstacle, 1.0 = one UV, 1.5 = a UV beside a wall, 2.0 = two UVs, ...
1 (S_2)   each UV's remaining energy as a fraction of e0 at its cube, plus each PoI's remaining data as
          a fraction of its initial data, summed over the PoIs in the cube.
========  ==========================================================================================
"""

from __future__ import annotations

import numpy as np

from disastervc.common.sim.scene import Scene

CUBE_M = 20.0
OBSTACLE_VALUE = 0.5
UV_VALUE = 1.0


def grid_shape(workzone_m: np.ndarray) -> tuple[int, int, int]:
    """(z, x, y) cube counts covering the workzone."""
    x, y, z = (int(np.ceil(side / CUBE_M - 1e-9)) for side in workzone_m)
    return z, x, y


def cube_index(position_m: np.ndarray, shape_zxy: tuple[int, int, int]) -> np.ndarray:
    """Flat index into a (z, x, y) grid of each position (..., 3); points on the far faces belong to the
    last cube."""
    nz, nx, ny = shape_zxy
    ix = np.clip((position_m[..., 0] // CUBE_M).astype(np.int64), 0, nx - 1)
    iy = np.clip((position_m[..., 1] // CUBE_M).astype(np.int64), 0, ny - 1)
    iz = np.clip((position_m[..., 2] // CUBE_M).astype(np.int64), 0, nz - 1)
    return (iz * nx + ix) * ny + iy


def obstacle_grid(scene: Scene) -> np.ndarray:
    """Channel 0's static part: OBSTACLE_VALUE in every cube that an obstacle overlaps with volume."""
    shape = grid_shape(scene.workzone_m)
    grid = np.zeros(shape, dtype=np.float32)
    for low, high in zip(scene.obstacle_min_m, scene.obstacle_max_m, strict=True):
        # cube i spans [i*CUBE, (i+1)*CUBE); it overlaps (low, high) iff i*CUBE < high and (i+1)*CUBE > low
        first = np.floor(low / CUBE_M).astype(int)
        last = np.ceil(high / CUBE_M).astype(int) - 1
        x0, y0, z0 = first
        x1, y1, z1 = np.minimum(last, [shape[1] - 1, shape[2] - 1, shape[0] - 1])
        grid[z0:z1 + 1, x0:x1 + 1, y0:y1 + 1] = OBSTACLE_VALUE
    return grid


class ObservationWriter:
    """Writes observations of N envs of one scene into a (N, 2, z, x, y) float32 array."""

    def __init__(self, scene: Scene) -> None:
        self.shape_zxy = grid_shape(scene.workzone_m)
        self.cells = int(np.prod(self.shape_zxy))
        self.static_channel0 = obstacle_grid(scene).reshape(-1)
        self.poi_cells = cube_index(scene.poi_position_m, self.shape_zxy)
        self.poi_initial_mbit = scene.poi_data_mbit

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return (2, *self.shape_zxy)

    def write(self, out: np.ndarray, uv_position_m: np.ndarray, uv_energy_fraction: np.ndarray,
              poi_remaining_mbit: np.ndarray) -> None:
        """out: (N, 2, z, x, y); uv_position_m: (N, U, 3); fractions (N, U); remaining (N, P)."""
        n_envs = out.shape[0]
        flat = out.reshape(n_envs, 2, self.cells)
        flat[:, 0, :] = self.static_channel0
        uv_cells = cube_index(uv_position_m, self.shape_zxy)  # (N, U)
        env_rows = np.arange(n_envs)
        for uv in range(uv_cells.shape[1]):  # one UV at a time, so UVs sharing a cube add up
            flat[env_rows, 0, uv_cells[:, uv]] += UV_VALUE
        env_offsets = env_rows[:, None] * self.cells
        poi_fraction = poi_remaining_mbit / self.poi_initial_mbit
        targets = np.concatenate([(self.poi_cells[None, :] + env_offsets).reshape(-1),
                                  (uv_cells + env_offsets).reshape(-1)])
        weights = np.concatenate([poi_fraction.reshape(-1), uv_energy_fraction.reshape(-1)])
        flat[:, 1, :] = np.bincount(targets, weights=weights, minlength=n_envs * self.cells).reshape(
            n_envs, self.cells)
