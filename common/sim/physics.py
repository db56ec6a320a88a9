"""DisasterSim's physics (section 3.1 of the paper) on arrays: the move table, the obstacle and
workzone tests, the channel (eqs 2-3), collection (eq 3) and fairness (eq 6).

Every function works on a leading batch of environments ``N`` and UVs ``U``; none keeps state. Each runs
the compiled kernels of :mod:`~disastervc.common.sim.kernels` over its inputs, the same kernels the
step (:func:`kernels.step_envs`) is made of, so there is one implementation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from disastervc.common.sim import kernels
from disastervc.common.sim.kernels import MIN_LINK_DISTANCE_M as MIN_LINK_DISTANCE_M
from disastervc.common.sim.params import SimParams


def channel_constants(params: SimParams) -> tuple[float, ...]:
    """The channel's parameters as the kernels take them: (f, psi_los, psi_nlos, alpha1, alpha2, Psi_tx,
    Psi_n, W, snr0)."""
    return tuple(float(value) for value in (
        params.freq_hz, params.psi_los_db, params.psi_nlos_db, params.alpha1, params.alpha2, params.ptx_dbm,
        params.noise_dbm, params.bandwidth_hz, params.snr0_db))


def slot_constants(params: SimParams) -> tuple[float, ...]:
    """(tau, speed, beta1, beta2, penalty, T, serviced radius, n_serviced) for :func:`kernels.step_envs`."""
    return tuple(float(value) for value in (
        params.tau_s, params.speed_mps, params.beta1_kj_per_m, params.beta2_kj_per_s, params.penalty, params.T,
        params.resolved_service_radius_m, params.n_serviced))


def move_table(params: SimParams) -> tuple[np.ndarray, np.ndarray]:
    """Displacement (A, 3) and length (A,) of every action triple, flattened as
    ``(polar * n_azimuth + azimuth) * n_distance + distance``.

    polar = linspace(0, pi, n_polar) from +z; azimuth = -pi + 2 pi k / n_azimuth from +x towards +y;
    distance = linspace(0, l_max_m, n_distance).
    """
    polar = np.linspace(0.0, np.pi, params.n_polar)
    azimuth = -np.pi + 2.0 * np.pi * np.arange(params.n_azimuth) / params.n_azimuth
    distance = np.linspace(0.0, params.l_max_m, params.n_distance)
    pol, azi, dist = np.meshgrid(polar, azimuth, distance, indexing="ij")
    direction = np.stack([np.sin(pol) * np.cos(azi), np.sin(pol) * np.sin(azi), np.cos(pol)], axis=-1)
    displacement = (direction * dist[..., None]).reshape(-1, 3)
    # cos(pi/2) is 6e-17, not 0: snap so a horizontal move stays exactly at its altitude.
    displacement[np.abs(displacement) < 1e-9] = 0.0
    return displacement, dist.reshape(-1).copy()


def canonical_moves(params: SimParams) -> np.ndarray:
    """(A,) int64: for every row of :func:`move_table`, the first row with the same displacement.

    With the defaults 200 rows hold 105 distinct moves: the 40 distance-0 rows all hover (row 0), and
    at polar 0 and pi every azimuth gives the same vertical move, so 64 rows are 8 moves. A policy can
    merge duplicate rows (e.g. sum their probabilities, or mask all but the canonical one)."""
    displacement, _ = move_table(params)
    _, first, inverse = np.unique(np.round(displacement, 6), axis=0, return_index=True, return_inverse=True)
    return first[inverse.reshape(-1)].astype(np.int64)


# --- obstacles and the workzone -------------------------------------------------------------------------


def _segments(start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    shape = np.broadcast_shapes(np.shape(start), np.shape(end))
    flat = [np.ascontiguousarray(np.broadcast_to(np.asarray(side, dtype=np.float64), shape)).reshape(-1, 3)
            for side in (start, end)]
    return flat[0], flat[1], shape[:-1]


def segment_hits_boxes(start: np.ndarray, end: np.ndarray, box_min: np.ndarray,
                       box_max: np.ndarray) -> np.ndarray:
    """Whether each segment start->end passes strictly inside any of K open boxes (slab method).

    start, end: (..., 3); box_min, box_max: (K, 3). Returns a bool array of shape ``start.shape[:-1]``.
    Touching a face or flying along it is not a hit, so UVs can hug walls where PoIs sit.
    """
    starts, ends, shape = _segments(start, end)
    out = np.zeros(starts.shape[0], dtype=bool)
    if box_min.shape[0]:
        kernels.segments_hit_all(starts, ends, np.ascontiguousarray(box_min, dtype=np.float64),
                                 np.ascontiguousarray(box_max, dtype=np.float64), out)
    return out.reshape(shape)


@dataclass(frozen=True)
class ObstacleColumns:
    """Boxes sorted into square columns of the (x, y) plane: a segment that starts in column (i, j) and
    moves at most ``reach_m`` along each axis can only enter the boxes listed for that column, which
    are the boxes meeting columns i-1..i+1 x j-1..j+1 widened by the reach (the edge columns reach out
    to infinity, so starts outside the workzone are covered too)."""

    column_m: float
    last: np.ndarray  # (2,) int64 index of the last column along x and y
    boxes: np.ndarray  # (n_x, n_y, C) int64 box numbers, each list padded with -1
    box_min: np.ndarray  # (K, 3)
    box_max: np.ndarray  # (K, 3)

    @classmethod
    def build(cls, box_min: np.ndarray, box_max: np.ndarray, workzone_m: np.ndarray,
              reach_m: float) -> ObstacleColumns:
        column_m = float(reach_m)
        counts = np.maximum(np.ceil(workzone_m[:2] / column_m).astype(np.int64), 1)
        near = []  # per axis (x, y): (n_columns, K) whether a box meets column i widened by the reach
        for axis, count in enumerate(counts):
            low = np.arange(count) * column_m - reach_m  # column i spans [i c, (i + 1) c)
            high = low + column_m + 2.0 * reach_m
            low[0], high[-1] = -np.inf, np.inf
            near.append((box_min[None, :, axis] <= high[:, None]) & (box_max[None, :, axis] >= low[:, None]))
        lists = [np.flatnonzero(near[0][i] & near[1][j]) for i in range(counts[0]) for j in range(counts[1])]
        boxes = np.full((len(lists), max(max(len(found) for found in lists), 1)), -1, dtype=np.int64)
        for row, found in enumerate(lists):
            boxes[row, :len(found)] = found
        return cls(column_m=column_m, last=counts - 1, boxes=boxes.reshape(*counts, -1),
                   box_min=np.ascontiguousarray(box_min, dtype=np.float64),
                   box_max=np.ascontiguousarray(box_max, dtype=np.float64))

    def hits(self, start: np.ndarray, end: np.ndarray) -> np.ndarray:
        """:func:`segment_hits_boxes` for segments that move at most ``reach_m`` along each axis."""
        starts, ends, shape = _segments(start, end)
        out = np.zeros(starts.shape[0], dtype=bool)
        kernels.segments_hit_listed(starts, ends, self.box_min, self.box_max, self.column_m, self.last, self.boxes, out)
        return out.reshape(shape)


def inside_workzone(points: np.ndarray, workzone_m: np.ndarray) -> np.ndarray:
    """Closed workzone [0, L] on every axis (z = 0 is the ground, where ground vehicles drive)."""
    flat = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.empty(flat.shape[0], dtype=bool)
    kernels.points_inside_workzone(flat, np.ascontiguousarray(workzone_m, dtype=np.float64), out)
    return out.reshape(np.shape(points)[:-1])


# --- the channel (eqs 2-3) ------------------------------------------------------------------------------


def link_geometry(uv_position_m: np.ndarray, poi_position_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (m, at least MIN_LINK_DISTANCE_M) and elevation angle (degrees in [0, 90]) of the line
    between a UV and a PoI, measured from the horizontal plane. Shapes broadcast over the last axis."""
    offset = np.asarray(uv_position_m, dtype=np.float64) - poi_position_m
    flat = np.ascontiguousarray(offset).reshape(-1, 3)
    distance, elevation = np.empty(flat.shape[0]), np.empty(flat.shape[0])
    kernels.link_geometry_rows(flat, distance, elevation)
    return distance.reshape(offset.shape[:-1]), elevation.reshape(offset.shape[:-1])


def _channel(distance_m: np.ndarray, elevation_deg: np.ndarray, params: SimParams) -> tuple[np.ndarray, np.ndarray]:
    distance, elevation = np.broadcast_arrays(np.asarray(distance_m, dtype=np.float64),
                                              np.asarray(elevation_deg, dtype=np.float64))
    snr, loss = np.empty(distance.size), np.empty(distance.size)
    kernels.channel_rows(np.ascontiguousarray(distance).reshape(-1), np.ascontiguousarray(elevation).reshape(-1),
                         channel_constants(params), snr, loss)
    return snr.reshape(distance.shape), loss.reshape(distance.shape)


def path_loss_db(distance_m: np.ndarray, elevation_deg: np.ndarray, params: SimParams) -> np.ndarray:
    """Eq 2: free-space loss 20 log10(4 pi f l / c) plus the LoS/NLoS excess, elevation in degrees."""
    return _channel(distance_m, elevation_deg, params)[1]


def snr_db(distance_m: np.ndarray, elevation_deg: np.ndarray, params: SimParams) -> np.ndarray:
    """snr = Psi_tx - omega (eq 2) - Psi_n, all in dB."""
    return _channel(distance_m, elevation_deg, params)[0]


def rate_mbit_per_s(snr: np.ndarray, params: SimParams) -> np.ndarray:
    """Shannon rate W log2(1 + snr) with snr converted from dB to linear, in Mbit/s."""
    values = np.asarray(snr, dtype=np.float64)
    out = np.empty(values.size)
    kernels.rate_rows(np.ascontiguousarray(values).reshape(-1), channel_constants(params), out)
    return out.reshape(values.shape)


# --- collection (eq 3) and fairness (eq 6) --------------------------------------------------------------


def jain_index(served_fraction: np.ndarray) -> np.ndarray:
    """Eq 6 over the last axis: (sum x)^2 / (P sum x^2); 0 where nothing was served."""
    values = np.asarray(served_fraction, dtype=np.float64)
    out = np.empty(values.shape[:-1])
    kernels.jain_rows(np.ascontiguousarray(values).reshape(-1, values.shape[-1]), out.reshape(-1))
    return out


def squared_distance_m2(uv_position_m: np.ndarray, poi_axes_m: np.ndarray) -> np.ndarray:
    """Squared UV-PoI distances: uv (..., 3) against PoI coordinates by axis (3, P) -> (..., P), in the
    order :func:`kernels.collect_uv` computes them. Only their order is used (nearest PoIs first), so no square
    root."""
    dx, dy, dz = (poi_axes_m[axis] - uv_position_m[..., axis, None] for axis in range(3))
    return dx * dx + dy * dy + dz * dz


def in_service_range(squared_m2: np.ndarray, params: SimParams) -> np.ndarray:
    """Whether each UV-PoI pair (squared 3D distance) is within the serviced-set radius
    (``params.resolved_service_radius_m``; the LoS range at snr0 by default), as :func:`kernels.collect_uv`."""
    radius_m = params.resolved_service_radius_m
    return squared_m2 <= radius_m * radius_m


def nearest_data_distance_m(uv_position_m: np.ndarray, poi_axes_m: np.ndarray, holding: np.ndarray) -> np.ndarray:
    """(N, U) 3D distance from each UV (N, U, 3) to the nearest PoI (axes (3, P)) where ``holding``
    (N, P); 0 in an env where no PoI holds data. (For potential-based shaping; not part of eq 9.)"""
    squared = np.where(holding[:, None, :], squared_distance_m2(uv_position_m, poi_axes_m), np.inf)
    nearest = squared.min(axis=-1, initial=np.inf)
    return np.sqrt(np.where(np.isfinite(nearest), nearest, 0.0))


def nearest_holding(squared_m2: np.ndarray, holding: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest PoIs (by ``squared_m2`` (..., P)) among those where ``holding`` (..., P), the
    rule :func:`kernels.collect_uv` serves by.

    Returns their indices (..., min(k, P)), nearest first (index 0 past the last one found), and whether
    each one is really served (fewer than k may hold data).
    """
    n_pois = squared_m2.shape[-1]
    squared = np.ascontiguousarray(squared_m2, dtype=np.float64).reshape(-1, n_pois)
    flags = np.ascontiguousarray(np.broadcast_to(holding, squared_m2.shape)).reshape(-1, n_pois)
    chosen = np.empty((squared.shape[0], min(k, n_pois)), dtype=np.int64)
    served = np.empty(chosen.shape, dtype=bool)
    kernels.select_rows(squared, flags, chosen, served)
    shape = (*squared_m2.shape[:-1], chosen.shape[1])
    return chosen.reshape(shape), served.reshape(shape)


def shared_service(nearest: np.ndarray, served: np.ndarray) -> np.ndarray:
    """(N,) whether two UVs of an env serve a common PoI, from (N, U, k) selections."""
    n_envs, n_uvs, k = nearest.shape
    if n_uvs == 1:
        return np.zeros(n_envs, dtype=bool)
    # unserved slots get distinct negative keys, so only served PoIs can collide
    keys = np.where(served, nearest, -1 - np.arange(n_uvs * k).reshape(n_uvs, k)).reshape(n_envs, -1)
    keys.sort(axis=1)
    return np.logical_or.reduce(keys[:, 1:] == keys[:, :-1], axis=1)


def _in_place(*arrays: np.ndarray) -> None:
    for array in arrays:
        if not (array.flags.c_contiguous and array.dtype == np.float64):
            raise ValueError("the per-PoI arrays are updated in place: they must be C-contiguous float64")


def collect_one_uv(uv_position_m: np.ndarray, collect_s: np.ndarray, active: np.ndarray,
                   poi_position_m: np.ndarray, remaining_mbit: np.ndarray, collected_mbit: np.ndarray,
                   dropped_mbit: np.ndarray, params: SimParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq 3 for one UV in each of N envs.

    The UV serves its ``n_serviced`` nearest PoIs that still hold data and lie within the serviced-set
    radius (``params.resolved_service_radius_m``, by default the LoS range at snr0; fewer if fewer
    qualify), each for collect_s / count seconds, count being that set's actual size. A PoI beyond the
    radius is neither collected nor dropped. A link at or above snr0 delivers min(remaining, rate *
    share); a link below it delivers nothing, and that same amount is counted as dropped (d_{t-} of eq 3, summed by
    eq 5) but stays at the PoI: a failed upload loses the transmission, not the PoI's data, which a
    later, better link can still collect. (Were dropped data removed, Table 1's zeta = 0.921 with
    sigma = 0.108 would mean collected + dropped = 1.03 of all data.) So a PoI only ever gives what
    is collected from it, and remaining + collected = initial data for every PoI.

    uv_position_m: (N, 3); collect_s: (N,); active: (N,) bool. The per-PoI arrays ``remaining_mbit``,
    ``collected_mbit`` and ``dropped_mbit`` (N, P) are updated in place. Returns this UV's collected
    and dropped Mbit in the slot (N,) and the number of PoIs it served (N,).
    """
    _in_place(remaining_mbit, collected_mbit, dropped_mbit)
    n_envs, n_pois = remaining_mbit.shape
    collected, dropped = np.zeros(n_envs), np.zeros(n_envs)
    count = np.zeros(n_envs, dtype=np.int64)
    kernels.collect_one_uv_rows(
        np.ascontiguousarray(uv_position_m, dtype=np.float64), np.asarray(collect_s, dtype=np.float64),
        np.asarray(active, dtype=bool), np.ascontiguousarray(poi_position_m, dtype=np.float64), remaining_mbit,
        collected_mbit, dropped_mbit, params.resolved_service_radius_m, params.n_serviced,
        channel_constants(params), collected, dropped, count)
    return collected, dropped, count


def collect_all_uvs(uv_position_m: np.ndarray, collect_s: np.ndarray, active: np.ndarray,
                    poi_position_m: np.ndarray, remaining_mbit: np.ndarray, collected_mbit: np.ndarray,
                    dropped_mbit: np.ndarray, params: SimParams) -> tuple[np.ndarray, np.ndarray]:
    """Eq 3 for every UV of N envs: :func:`collect_one_uv` for UV 0, 1, ... in turn (an earlier UV
    empties a shared PoI first), in one call.

    uv_position_m (N, U, 3), collect_s (N, U), active (N, U); per-PoI arrays (N, P) C-contiguous float64,
    updated in place. Returns collected and dropped Mbit per UV (N, U).
    """
    _in_place(remaining_mbit, collected_mbit, dropped_mbit)
    collected, dropped = np.zeros(np.shape(collect_s)), np.zeros(np.shape(collect_s))
    kernels.collect_envs(
        np.ascontiguousarray(uv_position_m, dtype=np.float64), np.ascontiguousarray(collect_s, dtype=np.float64),
        np.ascontiguousarray(active, dtype=bool), np.ascontiguousarray(poi_position_m, dtype=np.float64),
        remaining_mbit, collected_mbit, dropped_mbit, params.resolved_service_radius_m, params.n_serviced,
        channel_constants(params), collected, dropped)
    return collected, dropped
