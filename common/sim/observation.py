"""The paper's state s_t = (S_1, S_2) as a float32 voxel grid (section 3.2, "State Space").

The workzone is cut into cubes of ``CUBE_M`` metres; the default 1000 x 1000 x 200 m workzone gives
the paper's 50 x 50 x 10 cubes. Array layout is (channel, z, x, y):

========  ==========================================================================================
channel   value in a cube
========  ==========================================================================================
0 (S_1)   ``OBSTACLE_VALUE`` (2.0) if any obstacle overlaps the cube, plus the marker 2^-u of every UV u
          in it (:func:`uv_markers`): UV 0 adds 1.0, UV 1 0.5, UV 2 0.25, ... So 2.0 = obstacle, 1.0 =
          UV 0, 0.5 = UV 1, 2.5 = UV 1 beside a wall, 1.5 = UVs 0 and 1 in one cube. The markers of UVs
          sharing a cube add up; being distinct powers of two, each UV present can be read back from
          the binary digits (:func:`decode_uv_cubes`), exactly in float32 for up to 23 UVs (the
          obstacle bit and 23 markers fill the 24-bit significand). Swapping two UVs' positions
          therefore changes the observation, so a policy can tell which marker is its own.
1 (S_2)   each UV's remaining energy as a fraction of e0 at its cube, plus each PoI's remaining data as
          a fraction of its initial data, summed over the PoIs in the cube.
========  ==========================================================================================

Version history: the first encoding wrote 0.5 for an obstacle and 1.0 for every UV alike, so swapping
two UVs gave a bit-identical observation.
"""

from __future__ import annotations

import numpy as np

from disastervc.common.sim.kernels import compiled
from disastervc.common.sim.scene import Scene

CUBE_M = 20.0
OBSTACLE_VALUE = 2.0
"""Channel 0 of a cube that an obstacle overlaps (above every sum of UV markers, which is < 2)."""


def uv_markers(n_uvs: int) -> np.ndarray:
    """(U,) float64: what UV u adds to channel 0 of its cube, 2^-u (1.0, 0.5, 0.25, ...)."""
    return 2.0 ** -np.arange(n_uvs, dtype=np.float64)


def channel_high(scene: Scene) -> tuple[float, float]:
    """The largest value channels 0 and 1 can hold for ``scene``: an obstacle cube with every UV in it;
    the cube with the most PoIs (each full) and every UV (each at full energy)."""
    _, per_cube = np.unique(cube_index(scene.poi_position_m, grid_shape(scene.workzone_m)), return_counts=True)
    most_pois = int(per_cube.max()) if per_cube.size else 0
    return OBSTACLE_VALUE + float(uv_markers(scene.n_uvs).sum()), float(most_pois + scene.n_uvs)


def decode_uv_cubes(channel0: np.ndarray, n_uvs: int) -> np.ndarray:
    """(..., U) bool per cube of ``channel0`` (...): whether UV u is in it, read from the binary digits
    of the markers (the inverse of the channel 0 encoding)."""
    uv_part = np.mod(np.asarray(channel0, dtype=np.float64), OBSTACLE_VALUE)
    digits = np.floor(uv_part[..., None] * 2.0 ** np.arange(n_uvs)) % 2.0
    return digits.astype(bool)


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
    """Writes observations of N envs of one scene into a (N, 2, z, x, y) float32 array.

    :meth:`write` updates the array it wrote last time in place: it rewrites the cubes the UVs were
    in and are in, and the PoI cubes whose sum changed, each with its current value, equal bit for bit
    to the dense encoding (:meth:`write_dense`). It therefore expects nobody else to write into that
    array between calls; given another array (or after :meth:`forget`) it starts from scratch.
    """

    def __init__(self, scene: Scene) -> None:
        self.shape_zxy = grid_shape(scene.workzone_m)
        self.cells = int(np.prod(self.shape_zxy))
        self.static_channel0 = obstacle_grid(scene).reshape(-1)
        self.poi_cells = cube_index(scene.poi_position_m, self.shape_zxy)
        self.poi_initial_mbit = scene.poi_data_mbit
        # channel 1 as sums over the M distinct PoI cubes, indexed by "slot" instead of cube
        self.poi_cube_list, self.poi_slot = np.unique(self.poi_cells, return_inverse=True)
        self._cube_slot = np.full(self.cells, -1, dtype=np.int64)
        self._cube_slot[self.poi_cube_list] = np.arange(self.poi_cube_list.size)
        nz, nx, ny = self.shape_zxy
        self._cube_high = np.array([nx - 1, ny - 1, nz - 1])
        self._cube_stride = np.array([ny, 1, nx * ny])  # flat = (iz * nx + ix) * ny + iy
        self.forget()

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return (2, *self.shape_zxy)

    def forget(self) -> None:
        """Make the next :meth:`write` rewrite its whole array."""
        self._target: np.ndarray | None = None
        self._uv_cubes: np.ndarray | None = None  # (N, U) cubes the UVs were in
        self._uv_bins: np.ndarray | None = None  # (N, U) their bins (the empty bin if no PoI there)
        self._poi_sums: np.ndarray | None = None  # (N, M) channel 1 of the PoI cubes as written

    def uv_cubes(self, uv_position_m: np.ndarray) -> np.ndarray:
        """:func:`cube_index` of the UV positions (N, U, 3) -> (N, U)."""
        positions = np.ascontiguousarray(uv_position_m, dtype=np.float64)
        cubes = np.empty(positions.shape[:-1], dtype=np.int64)
        _uv_cubes(positions.reshape(-1, 3), self._cube_high, self._cube_stride, cubes.reshape(-1))
        return cubes

    def write(self, out: np.ndarray, uv_position_m: np.ndarray, uv_energy_fraction: np.ndarray,
              poi_remaining_mbit: np.ndarray) -> None:
        """out: (N, 2, z, x, y) C-contiguous; uv_position_m: (N, U, 3); fractions (N, U); remaining (N, P)."""
        n_envs, n_uvs = uv_energy_fraction.shape
        if not out.flags.c_contiguous:  # reshape(-1) would be a copy
            self.write_dense(out, uv_position_m, uv_energy_fraction, poi_remaining_mbit)
            return
        fresh = out is not self._target or self._uv_cubes is None or self._uv_cubes.shape != (n_envs, n_uvs)
        if fresh:
            self.forget()
            out.reshape(n_envs, 2, self.cells)[:, 0] = self.static_channel0
            out.reshape(n_envs, 2, self.cells)[:, 1] = 0.0
            self._uv_cubes = np.zeros((n_envs, n_uvs), dtype=np.int64)
            self._uv_bins = np.zeros((n_envs, n_uvs), dtype=np.int64)
            self._poi_sums = np.zeros((n_envs, self.poi_cube_list.size))
            self._markers = uv_markers(n_uvs)
        _write_incremental(out.reshape(-1), fresh, uv_position_m, uv_energy_fraction, poi_remaining_mbit,
                           self.static_channel0, self.poi_initial_mbit, self.poi_slot, self.poi_cube_list,
                           self._cube_slot, self._cube_high, self._cube_stride, self._markers, self._uv_cubes,
                           self._uv_bins, self._poi_sums)
        self._target = out

    def write_dense(self, out: np.ndarray, uv_position_m: np.ndarray, uv_energy_fraction: np.ndarray,
                    poi_remaining_mbit: np.ndarray) -> None:
        """The encoding from scratch over the whole grid (the reference for :meth:`write`)."""
        n_envs = out.shape[0]
        flat = out.reshape(n_envs, 2, self.cells)
        flat[:, 0, :] = self.static_channel0
        uv_cells = cube_index(uv_position_m, self.shape_zxy)  # (N, U)
        env_rows = np.arange(n_envs)
        markers = uv_markers(uv_cells.shape[1])
        for uv in range(uv_cells.shape[1]):  # one UV at a time, so UVs sharing a cube add up
            flat[env_rows, 0, uv_cells[:, uv]] += markers[uv]
        env_offsets = env_rows[:, None] * self.cells
        poi_fraction = poi_remaining_mbit / self.poi_initial_mbit
        targets = np.concatenate([(self.poi_cells[None, :] + env_offsets).reshape(-1),
                                  (uv_cells + env_offsets).reshape(-1)])
        weights = np.concatenate([poi_fraction.reshape(-1), uv_energy_fraction.reshape(-1)])
        flat[:, 1, :] = np.bincount(targets, weights=weights, minlength=n_envs * self.cells).reshape(
            n_envs, self.cells)
        if out is self._target:
            self.forget()


@compiled
def _cube_of(position_m, cube_high, cube_stride):
    """:func:`cube_index` of one position (3,): floor division by the cube side, clipped per axis."""
    flat = 0
    for axis in range(3):
        flat += min(max(np.int64(position_m[axis] // CUBE_M), 0), cube_high[axis]) * cube_stride[axis]
    return flat


@compiled
def _uv_cubes(positions_m, cube_high, cube_stride, out):
    for row in range(positions_m.shape[0]):
        out[row] = _cube_of(positions_m[row], cube_high, cube_stride)


@compiled
def _write_incremental(flat, fresh, uv_position_m, uv_energy_fraction, poi_remaining_mbit, static_channel0,
                       poi_initial_mbit, poi_slot, poi_cube_list, cube_slot, cube_high, cube_stride, markers,
                       uv_cubes, uv_bins, poi_sums):
    """:meth:`ObservationWriter.write` on a flat (N * 2 * cells) array that holds the last observation
    written (or the static part and zeros, ``fresh``). ``uv_cubes``, ``uv_bins`` (N, U) and ``poi_sums``
    (N, M) are what the last call wrote, updated here.

    Channel 1 of a cube is summed in the dense encoding's order (its PoIs by index, then its UVs by
    index) into bins: one per PoI cube (M), one per UV cube without PoIs (the first UV in it names it),
    and an empty bin that nothing is added to, so the float sums equal :meth:`write_dense`'s."""
    n_envs, n_uvs = uv_energy_fraction.shape
    n_slots, cells = poi_cube_list.shape[0], static_channel0.shape[0]
    empty_bin = n_slots + n_uvs
    cubes = np.empty(n_uvs, dtype=np.int64)
    bins = np.empty(n_uvs, dtype=np.int64)
    sums = np.empty(empty_bin + 1)
    for env in range(n_envs):
        channel0, channel1 = env * 2 * cells, env * 2 * cells + cells
        for uv in range(n_uvs):
            cubes[uv] = _cube_of(uv_position_m[env, uv], cube_high, cube_stride)
        # channel 0: static part, plus the markers of the UVs in the cube (distinct powers of two: exact)
        if not fresh:
            for uv in range(n_uvs):
                flat[channel0 + uv_cubes[env, uv]] = static_channel0[uv_cubes[env, uv]]
        for uv in range(n_uvs):
            marked = 0.0
            first = uv
            for other in range(n_uvs):
                if cubes[other] == cubes[uv]:
                    marked += markers[other]
                    first = min(first, other)
            flat[channel0 + cubes[uv]] = np.float64(static_channel0[cubes[uv]]) + marked
            slot = cube_slot[cubes[uv]]
            bins[uv] = slot if slot >= 0 else n_slots + first
        # channel 1: PoIs first, then UVs, each by index
        sums[:] = 0.0
        for poi in range(poi_slot.shape[0]):
            sums[poi_slot[poi]] += poi_remaining_mbit[env, poi] / poi_initial_mbit[poi]
        for uv in range(n_uvs):
            sums[bins[uv]] += uv_energy_fraction[env, uv]
        for slot in range(n_slots):
            if fresh or sums[slot] != poi_sums[env, slot]:
                flat[channel1 + poi_cube_list[slot]] = sums[slot]
                poi_sums[env, slot] = sums[slot]
        if not fresh:  # the cubes just left: their PoI sum now, or 0
            for uv in range(n_uvs):
                flat[channel1 + uv_cubes[env, uv]] = sums[uv_bins[env, uv]]
        for uv in range(n_uvs):
            flat[channel1 + cubes[uv]] = sums[bins[uv]]
            uv_cubes[env, uv] = cubes[uv]
            uv_bins[env, uv] = bins[uv] if bins[uv] < n_slots else empty_bin
