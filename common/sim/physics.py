"""DisasterSim's physics (section 3.1 of the paper), compiled with numba.

Each rule is written once, as a scalar function over one UV, one link or one box (``_move_uv``,
``_segment_hits_box``, ``_link_geometry``, ``_snr_db``, ``_rate``, ``_collect_uv``, ``_jain``), and
:func:`step_envs` runs a whole slot of N envs from them in one call: a step of the paper's 2 UVs and
250 PoIs is a few thousand floating-point operations, which NumPy spread over ~250 calls on arrays of
2-20 elements. The public functions keep their NumPy signatures (arrays with a leading batch of envs
``N`` and UVs ``U``, no state) and loop the same scalar functions over their inputs, so the planners,
the tests and the step share one implementation.

Kernels are compiled on first use (5-10 s for the step's, once per checkout) and cached under
``__pycache__`` (see :func:`compiled`): a process that finds the cache loads them in about 0.2 s, on
top of ~0.2 s to import numba. Every kernel the step calls lives in this one file because numba's cache
is invalidated when the cached kernel's own file changes, not when a kernel it calls in another file
does. ``error_model="numpy"`` gives division NumPy's IEEE rules (x / 0 is inf or nan), which the slab
test relies on.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from disastervc.common.sim.params import SPEED_OF_LIGHT_MPS, SimParams

MIN_LINK_DISTANCE_M = 1.0
"""Eq 2 is a far-field formula that diverges at zero distance; closer links count as 1 m."""
ENERGY_TOLERANCE_KJ = 1e-9
"""A UV can pay for a slot that costs up to this much more than it has left (rounding of the sums)."""


def compiled(function: Callable[..., Any]) -> Callable[..., Any]:
    """``numba.njit`` with the cache on and NumPy's float rules; where numba finds no writable cache folder
    (``__pycache__`` beside the file, NUMBA_CACHE_DIR, the user's cache: all read-only in an installed
    image) it compiles in every process instead of failing at import. Typed as a plain callable: numba's
    Dispatcher stubs do not describe calls with many arguments."""
    try:
        return njit(cache=True, error_model="numpy")(function)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return njit(error_model="numpy")(function)


def channel_constants(params: SimParams) -> tuple[float, ...]:
    """The channel's parameters as the kernels take them: (f, psi_los, psi_nlos, alpha1, alpha2, Psi_tx,
    Psi_n, W, snr0)."""
    return tuple(float(value) for value in (
        params.freq_hz, params.psi_los_db, params.psi_nlos_db, params.alpha1, params.alpha2, params.ptx_dbm,
        params.noise_dbm, params.bandwidth_hz, params.snr0_db))


def slot_constants(params: SimParams) -> tuple[float, ...]:
    """(tau, speed, beta1, beta2, penalty, T, serviced radius, n_serviced) for :func:`step_envs`."""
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

@compiled
def _segment_hits_box(start, end, box_min, box_max, box):
    """Whether the segment start -> end (3,) passes strictly inside open box ``box`` (slab method).

    On an axis the segment does not move along, (bound - origin) / 0 is -inf / +inf when the origin is
    strictly inside the slab (no constraint), a same-signed pair of infinities when it is outside (the
    entry is +inf or the exit -inf: no hit), and nan on a face (no hit). Touching a face or flying
    along it is not a hit, so UVs can hug walls where PoIs sit."""
    t_enter, t_exit = -np.inf, np.inf
    for axis in range(3):
        delta = end[axis] - start[axis]
        t_low = (box_min[box, axis] - start[axis]) / delta
        t_high = (box_max[box, axis] - start[axis]) / delta
        if t_low != t_low or t_high != t_high:  # nan: the origin is on a face of a slab it stays in
            return False
        t_enter = max(t_enter, min(t_low, t_high))
        t_exit = min(t_exit, max(t_low, t_high))
    return t_enter < t_exit and t_exit > 0.0 and t_enter < 1.0


@compiled
def _hits_listed(start, end, box_min, box_max, column_m, last, boxes):
    """:func:`_segment_hits_box` over the boxes that :class:`ObstacleColumns` lists for the start's column."""
    column_x = min(max(np.int64(start[0] // column_m), 0), last[0])
    column_y = min(max(np.int64(start[1] // column_m), 0), last[1])
    for slot in range(boxes.shape[2]):
        box = boxes[column_x, column_y, slot]
        if box < 0:  # the list is padded with -1
            return False
        if _segment_hits_box(start, end, box_min, box_max, box):
            return True
    return False


@compiled
def _segments_hit_all(start, end, box_min, box_max, out):
    for segment in range(start.shape[0]):
        hit = False
        for box in range(box_min.shape[0]):
            if _segment_hits_box(start[segment], end[segment], box_min, box_max, box):
                hit = True
                break
        out[segment] = hit


@compiled
def _segments_hit_listed(start, end, box_min, box_max, column_m, last, boxes, out):
    for segment in range(start.shape[0]):
        out[segment] = _hits_listed(start[segment], end[segment], box_min, box_max, column_m, last, boxes)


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
        _segments_hit_all(starts, ends, np.ascontiguousarray(box_min, dtype=np.float64),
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
        _segments_hit_listed(starts, ends, self.box_min, self.box_max, self.column_m, self.last, self.boxes, out)
        return out.reshape(shape)


@compiled
def _inside_workzone(point, workzone_m):
    """Closed workzone [0, L] on every axis (z = 0 is the ground, where ground vehicles drive)."""
    inside = True
    for axis in range(3):
        inside = inside and 0.0 <= point[axis] <= workzone_m[axis]
    return inside


@compiled
def _points_inside(points, workzone_m, out):
    for row in range(points.shape[0]):
        out[row] = _inside_workzone(points[row], workzone_m)


def inside_workzone(points: np.ndarray, workzone_m: np.ndarray) -> np.ndarray:
    """Closed workzone [0, L] on every axis (z = 0 is the ground, where ground vehicles drive)."""
    flat = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.empty(flat.shape[0], dtype=bool)
    _points_inside(flat, np.ascontiguousarray(workzone_m, dtype=np.float64), out)
    return out.reshape(np.shape(points)[:-1])


# --- the channel (eqs 2-3) ------------------------------------------------------------------------------

@compiled
def _link_geometry(offset_x, offset_y, offset_z):
    """Distance (m, at least MIN_LINK_DISTANCE_M) and elevation (degrees in [0, 90], from the horizontal
    plane) of a link whose UV sits at ``offset`` from its PoI."""
    horizontal = np.hypot(offset_x, offset_y)
    elevation_deg = np.arctan2(np.abs(offset_z), horizontal) * (180.0 / np.pi)  # what np.degrees computes
    distance = max(np.sqrt(horizontal * horizontal + offset_z * offset_z), MIN_LINK_DISTANCE_M)
    return distance, elevation_deg


@compiled
def _path_loss_db(distance_m, elevation_deg, channel):
    """Eq 2: free-space loss 20 log10(4 pi f l / c) plus the LoS/NLoS excess, elevation in degrees."""
    freq_hz, psi_los_db, psi_nlos_db, alpha1, alpha2 = channel[0], channel[1], channel[2], channel[3], channel[4]
    free_space = 20.0 * np.log10(4.0 * np.pi * freq_hz * distance_m / SPEED_OF_LIGHT_MPS)
    excess = psi_nlos_db + (psi_los_db - psi_nlos_db) / (1.0 + alpha1 * np.exp(-alpha2 * elevation_deg))
    return free_space + excess


@compiled
def _snr_db(distance_m, elevation_deg, channel):
    """snr = Psi_tx - omega (eq 2) - Psi_n, all in dB."""
    return channel[5] - _path_loss_db(distance_m, elevation_deg, channel) - channel[6]


@compiled
def _rate(snr, channel):
    """Shannon rate W log2(1 + snr) with snr converted from dB to linear, in Mbit/s."""
    return channel[7] * np.log2(1.0 + 10.0 ** (snr / 10.0)) / 1e6


@compiled
def _link_geometry_all(offset, distance, elevation):
    for row in range(offset.shape[0]):
        distance[row], elevation[row] = _link_geometry(offset[row, 0], offset[row, 1], offset[row, 2])


@compiled
def _channel_all(distance, elevation, channel, snr, loss):
    for row in range(distance.shape[0]):
        loss[row] = _path_loss_db(distance[row], elevation[row], channel)
        snr[row] = _snr_db(distance[row], elevation[row], channel)


@compiled
def _rate_all(snr, channel, out):
    for row in range(snr.shape[0]):
        out[row] = _rate(snr[row], channel)


def link_geometry(uv_position_m: np.ndarray, poi_position_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (m, at least MIN_LINK_DISTANCE_M) and elevation angle (degrees in [0, 90]) of the line
    between a UV and a PoI, measured from the horizontal plane. Shapes broadcast over the last axis."""
    offset = np.asarray(uv_position_m, dtype=np.float64) - poi_position_m
    flat = np.ascontiguousarray(offset).reshape(-1, 3)
    distance, elevation = np.empty(flat.shape[0]), np.empty(flat.shape[0])
    _link_geometry_all(flat, distance, elevation)
    return distance.reshape(offset.shape[:-1]), elevation.reshape(offset.shape[:-1])


def _channel(distance_m: np.ndarray, elevation_deg: np.ndarray, params: SimParams) -> tuple[np.ndarray, np.ndarray]:
    distance, elevation = np.broadcast_arrays(np.asarray(distance_m, dtype=np.float64),
                                              np.asarray(elevation_deg, dtype=np.float64))
    snr, loss = np.empty(distance.size), np.empty(distance.size)
    _channel_all(np.ascontiguousarray(distance).reshape(-1), np.ascontiguousarray(elevation).reshape(-1),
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
    _rate_all(np.ascontiguousarray(values).reshape(-1), channel_constants(params), out)
    return out.reshape(values.shape)


# --- collection (eq 3) and fairness (eq 6) --------------------------------------------------------------

@compiled
def _select_nearest(squared_m2, holding, chosen):
    """The up to ``len(chosen)`` PoIs nearest by ``squared_m2`` (P,) among those where ``holding`` (P,),
    written into ``chosen`` nearest first (equal distances: the lower index first); returns how many."""
    capacity, count = chosen.shape[0], 0
    for poi in range(squared_m2.shape[0]):
        if not holding[poi]:
            continue
        distance = squared_m2[poi]
        if count < capacity:
            place = count
            count += 1
        elif distance < squared_m2[chosen[capacity - 1]]:
            place = capacity - 1
        else:
            continue
        while place > 0 and squared_m2[chosen[place - 1]] > distance:
            chosen[place] = chosen[place - 1]
            place -= 1
        chosen[place] = poi
    return count


@compiled
def _collect_uv(uv_m, collect_s, poi_position_m, remaining_mbit, collected_mbit, dropped_mbit,
                radius_m, channel, squared_m2, holding, chosen):
    """Eq 3 for one active UV at ``uv_m`` (3,) of one env, whose per-PoI arrays (P,) it updates in place;
    ``squared_m2``, ``holding`` (P,) and ``chosen`` (n_serviced,) are scratch. Returns the Mbit it
    collected and dropped and how many PoIs it served (see :func:`collect_one_uv`)."""
    radius_m2 = radius_m * radius_m
    for poi in range(poi_position_m.shape[0]):
        dx = poi_position_m[poi, 0] - uv_m[0]
        dy = poi_position_m[poi, 1] - uv_m[1]
        dz = poi_position_m[poi, 2] - uv_m[2]
        squared_m2[poi] = dx * dx + dy * dy + dz * dz
        holding[poi] = squared_m2[poi] <= radius_m2 and remaining_mbit[poi] > 0.0
    count = _select_nearest(squared_m2, holding, chosen)
    share_s = collect_s / max(count, 1)
    got_total, lost_total = 0.0, 0.0
    for slot in range(count):
        poi = chosen[slot]
        distance, elevation = _link_geometry(uv_m[0] - poi_position_m[poi, 0], uv_m[1] - poi_position_m[poi, 1],
                                             uv_m[2] - poi_position_m[poi, 2])
        snr = _snr_db(distance, elevation, channel)
        available = remaining_mbit[poi]
        amount = min(available, _rate(snr, channel) * share_s)
        got = amount if snr >= channel[8] else 0.0
        lost = amount - got
        collected_mbit[poi] += got
        dropped_mbit[poi] += lost
        # got <= available, but a PoI drained exactly must read 0, not 1e-16
        remaining_mbit[poi] = 0.0 if got >= available else available - got
        got_total += got
        lost_total += lost
    return got_total, lost_total, count


@compiled
def _collect_env(uv_position_m, collect_s, active, poi_position_m, remaining_mbit, collected_mbit, dropped_mbit,
                 radius_m, n_serviced, channel, collected_out, dropped_out):
    """Eq 3 for the UVs (U, 3) of one env in index order (an earlier UV empties a shared PoI first)."""
    n_pois = poi_position_m.shape[0]
    squared_m2, holding = np.empty(n_pois), np.empty(n_pois, dtype=np.bool_)
    chosen = np.empty(min(n_serviced, n_pois), dtype=np.int64)
    for uv in range(uv_position_m.shape[0]):
        if active[uv]:
            collected_out[uv], dropped_out[uv], _ = _collect_uv(
                uv_position_m[uv], collect_s[uv], poi_position_m, remaining_mbit, collected_mbit, dropped_mbit,
                radius_m, channel, squared_m2, holding, chosen)
        else:
            collected_out[uv], dropped_out[uv] = 0.0, 0.0


@compiled
def _collect_all(uv_position_m, collect_s, active, poi_position_m, remaining_mbit, collected_mbit, dropped_mbit,
                 radius_m, n_serviced, channel, collected_out, dropped_out):
    for env in range(uv_position_m.shape[0]):
        _collect_env(uv_position_m[env], collect_s[env], active[env], poi_position_m, remaining_mbit[env],
                     collected_mbit[env], dropped_mbit[env], radius_m, n_serviced, channel, collected_out[env],
                     dropped_out[env])


@compiled
def _jain(collected_mbit, data_mbit):
    """Eq 6 on the fractions collected_mbit / data_mbit (P,): (sum x)^2 / (P sum x^2); 0 where nothing
    was served."""
    total, squares = 0.0, 0.0
    for poi in range(collected_mbit.shape[0]):
        fraction = collected_mbit[poi] / data_mbit[poi]
        total += fraction
        squares += fraction * fraction
    return total * total / (collected_mbit.shape[0] * squares) if squares > 0.0 else 0.0


@compiled
def _jain_rows(fractions, out):
    ones = np.ones(fractions.shape[1])
    for row in range(fractions.shape[0]):
        out[row] = _jain(fractions[row], ones)


def jain_index(served_fraction: np.ndarray) -> np.ndarray:
    """Eq 6 over the last axis: (sum x)^2 / (P sum x^2); 0 where nothing was served."""
    values = np.asarray(served_fraction, dtype=np.float64)
    out = np.empty(values.shape[:-1])
    _jain_rows(np.ascontiguousarray(values).reshape(-1, values.shape[-1]), out.reshape(-1))
    return out


def squared_distance_m2(uv_position_m: np.ndarray, poi_axes_m: np.ndarray) -> np.ndarray:
    """Squared UV-PoI distances: uv (..., 3) against PoI coordinates by axis (3, P) -> (..., P), in the
    order :func:`_collect_uv` computes them. Only their order is used (nearest PoIs first), so no square
    root."""
    dx, dy, dz = (poi_axes_m[axis] - uv_position_m[..., axis, None] for axis in range(3))
    return dx * dx + dy * dy + dz * dz


def in_service_range(squared_m2: np.ndarray, params: SimParams) -> np.ndarray:
    """Whether each UV-PoI pair (squared 3D distance) is within the serviced-set radius
    (``params.resolved_service_radius_m``; the LoS range at snr0 by default), as :func:`_collect_uv`."""
    radius_m = params.resolved_service_radius_m
    return squared_m2 <= radius_m * radius_m


def nearest_data_distance_m(uv_position_m: np.ndarray, poi_axes_m: np.ndarray, holding: np.ndarray) -> np.ndarray:
    """(N, U) 3D distance from each UV (N, U, 3) to the nearest PoI (axes (3, P)) where ``holding``
    (N, P); 0 in an env where no PoI holds data. (For potential-based shaping; not part of eq 9.)"""
    squared = np.where(holding[:, None, :], squared_distance_m2(uv_position_m, poi_axes_m), np.inf)
    nearest = squared.min(axis=-1, initial=np.inf)
    return np.sqrt(np.where(np.isfinite(nearest), nearest, 0.0))


@compiled
def _select_rows(squared_m2, holding, chosen, served):
    for row in range(squared_m2.shape[0]):
        count = _select_nearest(squared_m2[row], holding[row], chosen[row])
        for slot in range(chosen.shape[1]):
            served[row, slot] = slot < count
            if slot >= count:
                chosen[row, slot] = 0


def nearest_holding(squared_m2: np.ndarray, holding: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest PoIs (by ``squared_m2`` (..., P)) among those where ``holding`` (..., P), the
    rule :func:`_collect_uv` serves by.

    Returns their indices (..., min(k, P)), nearest first (index 0 past the last one found), and whether
    each one is really served (fewer than k may hold data).
    """
    n_pois = squared_m2.shape[-1]
    squared = np.ascontiguousarray(squared_m2, dtype=np.float64).reshape(-1, n_pois)
    flags = np.ascontiguousarray(np.broadcast_to(holding, squared_m2.shape)).reshape(-1, n_pois)
    chosen = np.empty((squared.shape[0], min(k, n_pois)), dtype=np.int64)
    served = np.empty(chosen.shape, dtype=bool)
    _select_rows(squared, flags, chosen, served)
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
    _collect_one_all(np.ascontiguousarray(uv_position_m, dtype=np.float64), np.asarray(collect_s, dtype=np.float64),
                     np.asarray(active, dtype=bool), np.ascontiguousarray(poi_position_m, dtype=np.float64),
                     remaining_mbit, collected_mbit, dropped_mbit, params.resolved_service_radius_m,
                     params.n_serviced, channel_constants(params), collected, dropped, count)
    return collected, dropped, count


@compiled
def _collect_one_all(uv_position_m, collect_s, active, poi_position_m, remaining_mbit, collected_mbit,
                     dropped_mbit, radius_m, n_serviced, channel, collected_out, dropped_out,
                     count_out):
    n_pois = poi_position_m.shape[0]
    squared_m2, holding = np.empty(n_pois), np.empty(n_pois, dtype=np.bool_)
    chosen = np.empty(min(n_serviced, n_pois), dtype=np.int64)
    for env in range(uv_position_m.shape[0]):
        if active[env]:
            collected_out[env], dropped_out[env], count_out[env] = _collect_uv(
                uv_position_m[env], collect_s[env], poi_position_m, remaining_mbit[env], collected_mbit[env],
                dropped_mbit[env], radius_m, channel, squared_m2, holding, chosen)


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
    _collect_all(np.ascontiguousarray(uv_position_m, dtype=np.float64),
                 np.ascontiguousarray(collect_s, dtype=np.float64), np.ascontiguousarray(active, dtype=bool),
                 np.ascontiguousarray(poi_position_m, dtype=np.float64),
                 remaining_mbit, collected_mbit, dropped_mbit, params.resolved_service_radius_m, params.n_serviced,
                 channel_constants(params), collected, dropped)
    return collected, dropped


# --- one slot (section 3.1, eq 9) -----------------------------------------------------------------------

@compiled
def _move_uv(position_m, move, displacement_m, length_m, workzone_m, box_min, box_max, column_m, last, boxes,
             target_m):
    """Where move ``move`` takes a UV at ``position_m`` (written into ``target_m``), its length, and
    whether it is refused: it leaves the workzone or crosses an obstacle."""
    for axis in range(3):
        target_m[axis] = position_m[axis] + displacement_m[move, axis]
    refused = not _inside_workzone(target_m, workzone_m)
    if not refused and box_min.shape[0]:
        refused = _hits_listed(position_m, target_m, box_min, box_max, column_m, last, boxes)
    return length_m[move], refused


@compiled
def _efficiency(collected_mbit, dropped_mbit, energy_kj):
    """(1/U) sum_u d_t^u / e_t^u * (1 - d_t-^u / (d_t^u + d_t-^u)) of eq 9; a UV that spent no energy
    or moved no data contributes 0."""
    total = 0.0
    for uv in range(collected_mbit.shape[0]):
        moved = collected_mbit[uv] + dropped_mbit[uv]
        if energy_kj[uv] > 0.0 and moved > 0.0:
            total += collected_mbit[uv] / energy_kj[uv] * (1.0 - dropped_mbit[uv] / moved)
    return total / collected_mbit.shape[0]


@compiled
def step_envs(actions, action_weights, displacement_m, length_m, workzone_m, box_min, box_max, column_m, last, boxes,
              poi_position_m, poi_data_mbit, uv_position_m, uv_energy_kj, uv_energy_used_kj, uv_depleted,
              remaining_mbit, collected_poi_mbit, dropped_poi_mbit, slot, constants, channel,
              reward, efficiency, penalty, collected_mbit, dropped_mbit, energy_kj, blocked, newly_depleted,
              terminated, truncated, kappa):
    """One slot of N envs: every UV moves (or is refused), pays, then collects (eq 3) in index order;
    then eq 9 scores the slot. The state arrays are updated
    in place and the slot's quantities written into the outputs (see SimCore.step and SlotResult).
    ``actions`` (N, U, 3) are (polar, azimuth, distance) indices; ``action_weights`` (3,) flattens them
    into rows of the move table."""
    tau_s, speed_mps, beta1, beta2, penalty_each, horizon, radius_m, n_serviced = constants
    n_envs, n_uvs = actions.shape[0], actions.shape[1]
    n_pois = poi_position_m.shape[0]
    target_m = np.empty(3)
    collect_s = np.empty(n_uvs)
    active = np.empty(n_uvs, dtype=np.bool_)
    squared_m2, holding = np.empty(n_pois), np.empty(n_pois, dtype=np.bool_)
    chosen = np.empty(min(np.int64(n_serviced), n_pois), dtype=np.int64)
    for env in range(n_envs):
        events = 0
        for uv in range(n_uvs):
            position_m = uv_position_m[env, uv]
            move = (actions[env, uv, 0] * action_weights[0] + actions[env, uv, 1] * action_weights[1]
                    + actions[env, uv, 2] * action_weights[2])
            length, refused = _move_uv(position_m, move, displacement_m, length_m, workzone_m, box_min,
                                       box_max, column_m, last, boxes, target_m)
            alive = not uv_depleted[env, uv]
            blocked[env, uv] = refused and length > 0.0 and alive
            flown_m = 0.0 if refused else length
            collect_s[uv] = tau_s - flown_m / speed_mps
            cost_kj = beta1 * flown_m + beta2 * collect_s[uv]
            newly_depleted[env, uv] = alive and uv_energy_kj[env, uv] + ENERGY_TOLERANCE_KJ < cost_kj
            uv_depleted[env, uv] = uv_depleted[env, uv] or newly_depleted[env, uv]
            active[uv] = alive and not newly_depleted[env, uv]
            spent_kj = cost_kj if active[uv] else 0.0
            uv_energy_kj[env, uv] -= spent_kj
            uv_energy_used_kj[env, uv] += spent_kj
            energy_kj[env, uv] = spent_kj
            if active[uv] and not refused:
                position_m[:] = target_m
            events += int(blocked[env, uv]) + int(newly_depleted[env, uv])
        for uv in range(n_uvs):
            collected_mbit[env, uv], dropped_mbit[env, uv] = 0.0, 0.0
            if active[uv]:
                collected_mbit[env, uv], dropped_mbit[env, uv], _ = _collect_uv(
                    uv_position_m[env, uv], collect_s[uv], poi_position_m, remaining_mbit[env],
                    collected_poi_mbit[env], dropped_poi_mbit[env], radius_m, channel, squared_m2, holding, chosen)
        kappa[env] = _jain(collected_poi_mbit[env], poi_data_mbit)
        efficiency[env] = _efficiency(collected_mbit[env], dropped_mbit[env], energy_kj[env]) * kappa[env]
        penalty[env] = penalty_each * events
        reward[env] = efficiency[env] - penalty[env]
        slot[env] += 1
        terminated[env] = True
        for uv in range(n_uvs):
            terminated[env] = terminated[env] and uv_depleted[env, uv]
        truncated[env] = slot[env] >= horizon and not terminated[env]


@compiled
def episode_metrics(collected_poi_mbit, dropped_poi_mbit, uv_energy_used_kj, total_data_mbit, kappa, collected,
                    dropped, energy, zeta, sigma, xi):
    """Eqs 4-7 per env from the state: Mbit collected and dropped over all PoIs, kJ used over all UVs,
    zeta (eq 4), sigma (eq 5, 0 before anything moved) and xi = zeta D (1 - sigma) kappa / energy
    (eq 7, 0 before any energy is spent), with the running ``kappa`` (eq 6) given."""
    for env in range(collected_poi_mbit.shape[0]):
        collected[env], dropped[env], energy[env] = 0.0, 0.0, 0.0
        for poi in range(collected_poi_mbit.shape[1]):
            collected[env] += collected_poi_mbit[env, poi]
            dropped[env] += dropped_poi_mbit[env, poi]
        for uv in range(uv_energy_used_kj.shape[1]):
            energy[env] += uv_energy_used_kj[env, uv]
        moved = collected[env] + dropped[env]
        zeta[env] = collected[env] / total_data_mbit
        sigma[env] = dropped[env] / moved if moved > 0.0 else 0.0
        numerator = zeta[env] * total_data_mbit * (1.0 - sigma[env]) * kappa[env]
        xi[env] = numerator / energy[env] if energy[env] > 0.0 else 0.0
