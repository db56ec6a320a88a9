"""DisasterSim's physics as pure, vectorised NumPy functions (section 3.1 of the paper).

Every function works on a leading batch of environments ``N`` and UVs ``U``; none keeps state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from disastervc.common.sim.params import SPEED_OF_LIGHT_MPS, SimParams

MIN_LINK_DISTANCE_M = 1.0
"""Eq 2 is a far-field formula that diverges at zero distance; closer links count as 1 m."""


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


def segment_hits_boxes(start: np.ndarray, end: np.ndarray, box_min: np.ndarray,
                       box_max: np.ndarray) -> np.ndarray:
    """Whether each segment start->end passes strictly inside any of K open boxes (slab method).

    start, end: (..., 3); box_min, box_max: (K, 3). Returns a bool array of shape ``start.shape[:-1]``.
    Touching a face or flying along it is not a hit, so UVs can hug walls where PoIs sit.
    """
    if box_min.shape[0] == 0:
        return np.zeros(start.shape[:-1], dtype=bool)
    return segment_hits_bounds(start, end, box_bounds(box_min, box_max))


def box_bounds(box_min: np.ndarray, box_max: np.ndarray) -> np.ndarray:
    """(2, 3, K): (min, max) x (x, y, z) x box, the layout :func:`segment_hits_bounds` wants (K last,
    so its element-wise work runs along the long axis)."""
    return np.ascontiguousarray(np.stack([box_min.T, box_max.T]))


def segment_hits_bounds(start: np.ndarray, end: np.ndarray, bounds_m: np.ndarray) -> np.ndarray:
    """:func:`segment_hits_boxes` with the boxes as :func:`box_bounds` (2, 3, K), K >= 1, or one set of
    K boxes per segment (2, 3, S, K) where S = prod(start.shape[:-1]).

    On an axis the segment does not move along, (bound - origin) / 0 is -inf / +inf when the origin is
    strictly inside the slab (no constraint), a same-signed pair of infinities when it is outside (the
    entry is +inf or the exit -inf: no hit), and nan on a face (nan fails every comparison: no hit).
    That is the slab method's rule for such axes without masking them out.
    """
    origin = start.reshape(-1, 3).T[:, :, None]  # (3, S, 1)
    delta = (end - start).reshape(-1, 3).T[:, :, None]
    per_segment = bounds_m if bounds_m.ndim == 4 else bounds_m[:, :, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (per_segment - origin) / delta  # (2, 3, S, K)
        t_enter = np.maximum.reduce(np.minimum(t[0], t[1]), axis=0)  # (S, K); both propagate nan
        t_exit = np.minimum.reduce(np.maximum(t[0], t[1]), axis=0)
        hit = (t_enter < t_exit) & (t_exit > 0.0) & (t_enter < 1.0)
    return np.logical_or.reduce(hit, axis=-1).reshape(start.shape[:-1])


@dataclass(frozen=True)
class ObstacleColumns:
    """Boxes sorted into square columns of the (x, y) plane: a segment that starts in column (i, j) and
    moves at most ``reach_m`` along each axis can only enter the boxes listed for that column, which
    are the boxes meeting columns i-1..i+1 x j-1..j+1 widened by the reach (the edge columns reach out
    to infinity, so starts outside the workzone are covered too)."""

    column_m: float
    last: np.ndarray  # (2,) index of the last column along x and y
    boxes: np.ndarray  # (n_x, n_y, C) box numbers; K (one past the last box) pads
    bounds_m: np.ndarray  # (2, 3, K + 1): the boxes in box_bounds layout, then a box nothing can enter

    @classmethod
    def build(cls, box_min: np.ndarray, box_max: np.ndarray, workzone_m: np.ndarray,
              reach_m: float) -> ObstacleColumns:
        column_m = float(reach_m)
        counts = np.maximum(np.ceil(workzone_m[:2] / column_m).astype(int), 1)
        near = []  # per axis (x, y): (n_columns, K) whether a box meets column i widened by the reach
        for axis, count in enumerate(counts):
            low = np.arange(count) * column_m - reach_m  # column i spans [i c, (i + 1) c)
            high = low + column_m + 2.0 * reach_m
            low[0], high[-1] = -np.inf, np.inf
            near.append((box_min[None, :, axis] <= high[:, None]) & (box_max[None, :, axis] >= low[:, None]))
        lists = [np.flatnonzero(near[0][i] & near[1][j]) for i in range(counts[0]) for j in range(counts[1])]
        n_boxes = box_min.shape[0]
        boxes = np.full((len(lists), max(max(len(found) for found in lists), 1)), n_boxes)
        for row, found in enumerate(lists):
            boxes[row, :len(found)] = found
        never_min, never_max = np.full((1, 3), -2e9), np.full((1, 3), -1e9)  # below ground: never entered
        bounds = box_bounds(np.vstack([box_min, never_min]), np.vstack([box_max, never_max]))
        return cls(column_m=column_m, last=counts - 1, boxes=boxes.reshape(*counts, -1), bounds_m=bounds)

    def hits(self, start: np.ndarray, end: np.ndarray) -> np.ndarray:
        """:func:`segment_hits_boxes` for segments that move at most ``reach_m`` along each axis."""
        column = np.minimum(np.maximum((start[..., :2] // self.column_m).astype(np.int64), 0), self.last)
        boxes = self.boxes[column[..., 0], column[..., 1]].reshape(-1, self.boxes.shape[-1])  # (S, C)
        return segment_hits_bounds(start, end, self.bounds_m[:, :, boxes])


def inside_workzone(points: np.ndarray, workzone_m: np.ndarray) -> np.ndarray:
    """Closed workzone [0, L] on every axis (z = 0 is the ground, where ground vehicles drive)."""
    axes = points.T  # reduce over a leading axis: fast for small trailing shapes
    inside = (axes >= 0.0) & (axes <= workzone_m.reshape(-1, *(1,) * (axes.ndim - 1)))
    return np.logical_and.reduce(inside, axis=0).T


def path_loss_db(distance_m: np.ndarray, elevation_deg: np.ndarray, params: SimParams) -> np.ndarray:
    """Eq 2: free-space loss 20 log10(4 pi f l / c) plus the LoS/NLoS excess, elevation in degrees."""
    free_space = 20.0 * np.log10(4.0 * np.pi * params.freq_hz * distance_m / SPEED_OF_LIGHT_MPS)
    excess = params.psi_nlos_db + (params.psi_los_db - params.psi_nlos_db) / (
        1.0 + params.alpha1 * np.exp(-params.alpha2 * elevation_deg))
    return free_space + excess


def link_geometry(uv_position_m: np.ndarray, poi_position_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (m, at least MIN_LINK_DISTANCE_M) and elevation angle (degrees in [0, 90]) of the line
    between a UV and a PoI, measured from the horizontal plane. Shapes broadcast over the last axis."""
    offset = uv_position_m - poi_position_m
    horizontal = np.hypot(offset[..., 0], offset[..., 1])
    elevation_deg = np.degrees(np.arctan2(np.abs(offset[..., 2]), horizontal))
    distance = np.maximum(np.sqrt(horizontal * horizontal + offset[..., 2] ** 2), MIN_LINK_DISTANCE_M)
    return distance, elevation_deg


def snr_db(distance_m: np.ndarray, elevation_deg: np.ndarray, params: SimParams) -> np.ndarray:
    """snr = Psi_tx - omega (eq 2) - Psi_n, all in dB."""
    return params.ptx_dbm - path_loss_db(distance_m, elevation_deg, params) - params.noise_dbm


def rate_mbit_per_s(snr: np.ndarray, params: SimParams) -> np.ndarray:
    """Shannon rate W log2(1 + snr) with snr converted from dB to linear, in Mbit/s."""
    return params.bandwidth_hz * np.log2(1.0 + 10.0 ** (snr / 10.0)) / 1e6


def jain_index(served_fraction: np.ndarray) -> np.ndarray:
    """Eq 6 over the last axis: (sum x)^2 / (P sum x^2); 0 where nothing was served."""
    total = np.add.reduce(served_fraction, axis=-1)  # ufunc reduce: .sum() without its Python wrapper
    squares = np.add.reduce(served_fraction * served_fraction, axis=-1)
    count = served_fraction.shape[-1]
    served = squares > 0.0
    return np.where(served, total * total / (count * np.where(served, squares, 1.0)), 0.0)


def squared_distance_m2(uv_position_m: np.ndarray, poi_axes_m: np.ndarray) -> np.ndarray:
    """Squared UV-PoI distances: uv (..., 3) against PoI coordinates by axis (3, P) -> (..., P). Only
    their order is used (nearest PoIs first), so no square root."""
    dx, dy, dz = (poi_axes_m[axis] - uv_position_m[..., axis, None] for axis in range(3))
    return dx * dx + dy * dy + dz * dz


def in_service_range(squared_m2: np.ndarray, params: SimParams) -> np.ndarray:
    """Whether each UV-PoI pair (squared 3D distance) is within the serviced-set radius
    (``params.resolved_service_radius_m``; the LoS range at snr0 by default)."""
    radius_m = params.resolved_service_radius_m
    return squared_m2 <= radius_m * radius_m


def nearest_data_distance_m(uv_position_m: np.ndarray, poi_axes_m: np.ndarray, holding: np.ndarray) -> np.ndarray:
    """(N, U) 3D distance from each UV (N, U, 3) to the nearest PoI (axes (3, P)) where ``holding``
    (N, P); 0 in an env where no PoI holds data. (For potential-based shaping; not part of eq 9.)"""
    squared = np.where(holding[:, None, :], squared_distance_m2(uv_position_m, poi_axes_m), np.inf)
    nearest = squared.min(axis=-1, initial=np.inf)
    return np.sqrt(np.where(np.isfinite(nearest), nearest, 0.0))


def nearest_holding(squared_m2: np.ndarray, holding: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest PoIs (by ``squared_m2`` (..., P)) among those where ``holding`` (..., P).

    Returns their indices (..., k) in argpartition's order (the order the per-UV sums run in) and
    whether each one is really served (fewer than k may hold data).
    """
    masked = np.where(holding, squared_m2, np.inf)
    n_pois = masked.shape[-1]
    if k < n_pois:
        nearest = np.argpartition(masked, k - 1, axis=-1)[..., :k]
    else:
        nearest = np.broadcast_to(np.arange(n_pois), masked.shape)
    rows = np.arange(0, masked.size, n_pois).reshape(*masked.shape[:-1], 1)
    served = masked.reshape(-1)[nearest + rows] < np.inf
    return nearest, served


def serve_amounts(uv_position_m: np.ndarray, poi_position_m: np.ndarray, served: np.ndarray,
                  share_s: np.ndarray, available_mbit: np.ndarray,
                  params: SimParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq 3 on selected links: what each link moves in ``share_s`` seconds, and how much of it arrives.

    uv_position_m (..., 1, 3) against the selected PoIs' positions (..., k, 3); served, available (..., k);
    share_s (...). Returns (amount, got, lost) (..., k): amount = min(available, rate * share) on a served
    link (0 otherwise), got = amount where snr >= snr0, lost = amount - got.
    """
    distance, elevation = link_geometry(uv_position_m, poi_position_m)
    snr = snr_db(distance, elevation, params)
    amount = np.where(served, np.minimum(available_mbit, rate_mbit_per_s(snr, params) * share_s[..., None]),
                      0.0)
    got = np.where(snr >= params.snr0_db, amount, 0.0)
    return amount, got, amount - got


def drained_remaining(collected_mbit: np.ndarray, available_mbit: np.ndarray) -> np.ndarray:
    """What a PoI holds after giving ``collected_mbit`` (dropped data stays: see collect_one_uv)."""
    # collected <= available, but a PoI drained exactly must read 0, not 1e-16.
    return np.where(collected_mbit >= available_mbit, 0.0, available_mbit - collected_mbit)


def collect_one_uv(uv_position_m: np.ndarray, collect_s: np.ndarray, active: np.ndarray,
                   poi_position_m: np.ndarray, remaining_mbit: np.ndarray, collected_mbit: np.ndarray,
                   dropped_mbit: np.ndarray, params: SimParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq 3 for one UV in each of N envs (the general, sequential path; see :func:`collect_all_uvs`).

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
    squared_m2 = squared_distance_m2(uv_position_m, poi_position_m.T)
    holding = in_service_range(squared_m2, params) & (remaining_mbit > 0.0) & active[:, None]
    nearest, served = nearest_holding(squared_m2, holding, params.n_serviced)
    rows = np.arange(remaining_mbit.shape[0])[:, None]
    count = np.add.reduce(served, axis=1)
    available = remaining_mbit[rows, nearest]
    amount, got, lost = serve_amounts(uv_position_m[:, None, :], poi_position_m[nearest], served,
                                      collect_s / np.maximum(count, 1), available, params)
    collected_mbit[rows, nearest] += got
    dropped_mbit[rows, nearest] += lost
    remaining_mbit[rows, nearest] = drained_remaining(got, available)
    return np.add.reduce(got, axis=1), np.add.reduce(lost, axis=1), count


def shared_service(nearest: np.ndarray, served: np.ndarray) -> np.ndarray:
    """(N,) whether two UVs of an env serve a common PoI, from (N, U, k) selections."""
    n_envs, n_uvs, k = nearest.shape
    if n_uvs == 1:
        return np.zeros(n_envs, dtype=bool)
    # unserved slots get distinct negative keys, so only served PoIs can collide
    keys = np.where(served, nearest, -1 - np.arange(n_uvs * k).reshape(n_uvs, k)).reshape(n_envs, -1)
    keys.sort(axis=1)
    return np.logical_or.reduce(keys[:, 1:] == keys[:, :-1], axis=1)


def collect_all_uvs(uv_position_m: np.ndarray, collect_s: np.ndarray, active: np.ndarray,
                    poi_position_m: np.ndarray, remaining_mbit: np.ndarray, collected_mbit: np.ndarray,
                    dropped_mbit: np.ndarray, params: SimParams,
                    poi_axes_m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Eq 3 for every UV of N envs: the result of :func:`collect_one_uv` for UV 0, 1, ... in turn.

    In index order an earlier UV empties a shared PoI first, so a later UV depends on the earlier ones
    only through the PoIs they served. Where no two UVs of an env pick a common PoI from the slot's
    start state, every UV's pick and amounts are those of the sequential order (a PoI that an earlier
    UV drained was not among a later UV's nearest, and removing non-chosen PoIs leaves the k nearest
    unchanged), so all UVs are done at once. In envs with a shared PoI, UV 0 (which sees the start
    state either way) is kept and UVs 1, 2, ... are redone one by one.

    uv_position_m (N, U, 3), collect_s (N, U), active (N, U); per-PoI arrays (N, P) contiguous, updated
    in place; ``poi_axes_m`` is ``poi_position_m.T`` made contiguous, if the caller keeps one. Returns
    collected and dropped Mbit per UV (N, U).
    """
    n_envs, n_pois = remaining_mbit.shape
    n_uvs = uv_position_m.shape[1]
    poi_axes_m = np.ascontiguousarray(poi_position_m.T) if poi_axes_m is None else poi_axes_m
    squared_m2 = squared_distance_m2(uv_position_m, poi_axes_m)
    holding = in_service_range(squared_m2, params) & (remaining_mbit > 0.0)[:, None, :] & active[:, :, None]
    nearest, served = nearest_holding(squared_m2, holding, params.n_serviced)  # (N, U, k)
    flat = nearest + (np.arange(n_envs) * n_pois)[:, None, None]
    available = remaining_mbit.reshape(-1)[flat]
    share_s = collect_s / np.maximum(np.add.reduce(served, axis=-1), 1)
    amount, got, lost = serve_amounts(uv_position_m[:, :, None, :], poi_position_m[nearest], served,
                                      share_s, available, params)
    collected, dropped = np.add.reduce(got, axis=-1), np.add.reduce(lost, axis=-1)
    shared = shared_service(nearest, served)
    any_shared = shared.any()
    apply = served & ~(shared[:, None, None] & (np.arange(n_uvs) > 0)[:, None]) if any_shared else served
    pick = np.flatnonzero(apply)
    where_flat = flat.take(pick)
    collected_mbit.reshape(-1)[where_flat] += got.take(pick)
    dropped_mbit.reshape(-1)[where_flat] += lost.take(pick)
    remaining_mbit.reshape(-1)[where_flat] = drained_remaining(got.take(pick), available.take(pick))
    if any_shared:
        _collect_sequential(np.flatnonzero(shared), uv_position_m, collect_s, active, poi_position_m,
                            remaining_mbit, collected_mbit, dropped_mbit, params, collected, dropped)
    return collected, dropped


def _collect_sequential(rows: np.ndarray, uv_position_m: np.ndarray, collect_s: np.ndarray,
                        active: np.ndarray, poi_position_m: np.ndarray, remaining_mbit: np.ndarray,
                        collected_mbit: np.ndarray, dropped_mbit: np.ndarray, params: SimParams,
                        collected: np.ndarray, dropped: np.ndarray) -> None:
    """:func:`collect_one_uv` for UVs 1, 2, ... on the envs ``rows``, written back into the full arrays."""
    remaining, got, lost = remaining_mbit[rows], collected_mbit[rows], dropped_mbit[rows]
    for uv in range(1, uv_position_m.shape[1]):
        collected[rows, uv], dropped[rows, uv], _ = collect_one_uv(
            uv_position_m[rows, uv], collect_s[rows, uv], active[rows, uv], poi_position_m, remaining, got,
            lost, params)
    remaining_mbit[rows], collected_mbit[rows], dropped_mbit[rows] = remaining, got, lost
