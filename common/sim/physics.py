"""DisasterSim's physics as pure, vectorised NumPy functions (section 3.1 of the paper).

Every function works on a leading batch of environments ``N`` and UVs ``U``; none keeps state.
"""

from __future__ import annotations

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


def segment_hits_boxes(start: np.ndarray, end: np.ndarray, box_min: np.ndarray,
                       box_max: np.ndarray) -> np.ndarray:
    """Whether each segment start->end passes strictly inside any of K open boxes (slab method).

    start, end: (..., 3); box_min, box_max: (K, 3). Returns a bool array of shape ``start.shape[:-1]``.
    Touching a face or flying along it is not a hit, so UVs can hug walls where PoIs sit.
    """
    if box_min.shape[0] == 0:
        return np.zeros(start.shape[:-1], dtype=bool)
    origin = start[..., None, :]  # (..., 1, 3)
    delta = (end - start)[..., None, :]
    moving = delta != 0.0
    safe_delta = np.where(moving, delta, 1.0)
    t_low = (box_min - origin) / safe_delta
    t_high = (box_max - origin) / safe_delta
    t_enter_axis = np.where(moving, np.minimum(t_low, t_high), -np.inf)
    t_exit_axis = np.where(moving, np.maximum(t_low, t_high), np.inf)
    # An axis the segment does not move along must already be strictly inside the slab.
    static_inside = moving | ((origin > box_min) & (origin < box_max))
    t_enter = np.max(t_enter_axis, axis=-1)
    t_exit = np.min(t_exit_axis, axis=-1)
    hit = np.all(static_inside, axis=-1) & (t_enter < t_exit) & (t_exit > 0.0) & (t_enter < 1.0)
    return np.any(hit, axis=-1)


def inside_workzone(points: np.ndarray, workzone_m: np.ndarray) -> np.ndarray:
    """Closed workzone [0, L] on every axis (z = 0 is the ground, where ground vehicles drive)."""
    return np.all((points >= 0.0) & (points <= workzone_m), axis=-1)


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
    total = served_fraction.sum(axis=-1)
    squares = (served_fraction * served_fraction).sum(axis=-1)
    count = served_fraction.shape[-1]
    with np.errstate(invalid="ignore", divide="ignore"):
        index = np.where(squares > 0.0, total * total / (count * np.where(squares > 0, squares, 1.0)), 0.0)
    return index


def collect_one_uv(uv_position_m: np.ndarray, collect_s: np.ndarray, active: np.ndarray,
                   poi_position_m: np.ndarray, remaining_mbit: np.ndarray, collected_mbit: np.ndarray,
                   dropped_mbit: np.ndarray, params: SimParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq 3 for one UV in each of N envs.

    The UV serves its ``n_serviced`` nearest PoIs that still hold data (fewer if fewer remain), each for
    collect_s / count seconds. A link at or above snr0 delivers min(remaining, rate * share); a link
    below it delivers nothing and the same amount is dropped (lost in transmission, so it leaves the PoI).

    uv_position_m: (N, 3); collect_s: (N,); active: (N,) bool. The per-PoI arrays ``remaining_mbit``,
    ``collected_mbit`` and ``dropped_mbit`` (N, P) are updated in place. Returns this UV's collected
    and dropped Mbit in the slot (N,) and the number of PoIs it served (N,).
    """
    n_envs, n_pois = remaining_mbit.shape
    offset = poi_position_m[None, :, :] - uv_position_m[:, None, :]
    squared = np.einsum("npk,npk->np", offset, offset)
    holding = (remaining_mbit > 0.0) & active[:, None]
    squared[~holding] = np.inf
    k = min(params.n_serviced, n_pois)
    if k < n_pois:
        nearest = np.argpartition(squared, k - 1, axis=1)[:, :k]
    else:
        nearest = np.broadcast_to(np.arange(n_pois), (n_envs, n_pois))
    rows = np.arange(n_envs)[:, None]
    served = np.isfinite(squared[rows, nearest])
    count = served.sum(axis=1)
    share_s = collect_s / np.maximum(count, 1)
    distance, elevation = link_geometry(uv_position_m[:, None, :], poi_position_m[nearest])
    snr = snr_db(distance, elevation, params)
    available = remaining_mbit[rows, nearest]
    amount = np.where(served, np.minimum(available, rate_mbit_per_s(snr, params) * share_s[:, None]), 0.0)
    good = snr >= params.snr0_db
    got = np.where(good, amount, 0.0)
    lost = amount - got
    collected_mbit[rows, nearest] += got
    dropped_mbit[rows, nearest] += lost
    # amount <= available, but a PoI drained exactly must read 0, not 1e-16.
    remaining_mbit[rows, nearest] = np.where(amount >= available, 0.0, available - amount)
    return got.sum(axis=1), lost.sum(axis=1), count
