"""DisasterSim's physics as compiled scalar kernels (section 3.1 of the paper).

Each rule is written once, as a function over one UV, one link or one box (:func:`move_uv`,
:func:`segment_hits_box`, :func:`link_geometry`, :func:`snr_db`, :func:`rate_mbit_per_s`,
:func:`collect_uv`, :func:`jain_index`), and :func:`step_envs` runs a whole slot of N envs from them in one
call: a step of the paper's 2 UVs and 250 PoIs is a few thousand floating-point operations, which NumPy
spread over ~250 calls on arrays of 2-20 elements. :mod:`~disastervc.common.sim.physics` is the array
interface over the same kernels (its functions loop them over their inputs), so the planners, the tests
and the step share one implementation.

Kernels are compiled on first use (5-10 s for the step's, once per checkout) and cached under
``__pycache__`` (see :func:`compiled`): a process that finds the cache loads them in about 0.2 s, on top
of ~0.2 s to import numba. Every kernel that another calls lives in this one file because numba's cache
is invalidated when the cached kernel's own file changes, not when a kernel it calls in another file
does. ``error_model="numpy"`` gives division NumPy's IEEE rules (x / 0 is inf or nan), which the slab
test relies on. Quantities are Mbit, kJ, metres, seconds and dB.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit

from disastervc.common.sim.params import SPEED_OF_LIGHT_MPS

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


# --- obstacles and the workzone ------------------------------------------------------------------------------

@compiled
def segment_hits_box(start, end, box_min, box_max, box):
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
def segment_hits_listed(start, end, box_min, box_max, column_m, last, boxes):
    """:func:`segment_hits_box` over the boxes that
    :class:`~disastervc.common.sim.physics.ObstacleColumns` lists for the start's column."""
    column_x = min(max(np.int64(start[0] // column_m), 0), last[0])
    column_y = min(max(np.int64(start[1] // column_m), 0), last[1])
    for slot in range(boxes.shape[2]):
        box = boxes[column_x, column_y, slot]
        if box < 0:  # the list is padded with -1
            return False
        if segment_hits_box(start, end, box_min, box_max, box):
            return True
    return False


@compiled
def segments_hit_all(start, end, box_min, box_max, out):
    for segment in range(start.shape[0]):
        hit = False
        for box in range(box_min.shape[0]):
            if segment_hits_box(start[segment], end[segment], box_min, box_max, box):
                hit = True
                break
        out[segment] = hit


@compiled
def segments_hit_listed(start, end, box_min, box_max, column_m, last, boxes, out):
    for segment in range(start.shape[0]):
        out[segment] = segment_hits_listed(start[segment], end[segment], box_min, box_max, column_m, last, boxes)


@compiled
def point_inside_workzone(point, workzone_m):
    """Closed workzone [0, L] on every axis (z = 0 is the ground, where ground vehicles drive)."""
    inside = True
    for axis in range(3):
        inside = inside and 0.0 <= point[axis] <= workzone_m[axis]
    return inside


@compiled
def points_inside_workzone(points, workzone_m, out):
    for row in range(points.shape[0]):
        out[row] = point_inside_workzone(points[row], workzone_m)


# --- the channel (eqs 2-3) -----------------------------------------------------------------------------------

@compiled
def link_geometry(offset_x, offset_y, offset_z):
    """Distance (m, at least MIN_LINK_DISTANCE_M) and elevation (degrees in [0, 90], from the horizontal
    plane) of a link whose UV sits at ``offset`` from its PoI."""
    horizontal = np.hypot(offset_x, offset_y)
    elevation_deg = np.arctan2(np.abs(offset_z), horizontal) * (180.0 / np.pi)  # what np.degrees computes
    distance = max(np.sqrt(horizontal * horizontal + offset_z * offset_z), MIN_LINK_DISTANCE_M)
    return distance, elevation_deg


@compiled
def path_loss_db(distance_m, elevation_deg, channel):
    """Eq 2: free-space loss 20 log10(4 pi f l / c) plus the LoS/NLoS excess, elevation in degrees."""
    freq_hz, psi_los_db, psi_nlos_db, alpha1, alpha2 = channel[0], channel[1], channel[2], channel[3], channel[4]
    free_space = 20.0 * np.log10(4.0 * np.pi * freq_hz * distance_m / SPEED_OF_LIGHT_MPS)
    excess = psi_nlos_db + (psi_los_db - psi_nlos_db) / (1.0 + alpha1 * np.exp(-alpha2 * elevation_deg))
    return free_space + excess


@compiled
def snr_from_loss_db(loss_db, channel):
    """snr = Psi_tx - omega - Psi_n, all in dB, from eq 2's loss omega."""
    return channel[5] - loss_db - channel[6]


@compiled
def snr_db(distance_m, elevation_deg, channel):
    """snr = Psi_tx - omega (eq 2) - Psi_n, all in dB."""
    return snr_from_loss_db(path_loss_db(distance_m, elevation_deg, channel), channel)


@compiled
def rate_mbit_per_s(snr, channel):
    """Shannon rate W log2(1 + snr) with snr converted from dB to linear, in Mbit/s."""
    return channel[7] * np.log2(1.0 + 10.0 ** (snr / 10.0)) / 1e6


@compiled
def link_geometry_rows(offset, distance, elevation):
    for row in range(offset.shape[0]):
        distance[row], elevation[row] = link_geometry(offset[row, 0], offset[row, 1], offset[row, 2])


@compiled
def channel_rows(distance, elevation, channel, snr, loss):
    for row in range(distance.shape[0]):
        loss[row] = path_loss_db(distance[row], elevation[row], channel)
        snr[row] = snr_from_loss_db(loss[row], channel)


@compiled
def rate_rows(snr, channel, out):
    for row in range(snr.shape[0]):
        out[row] = rate_mbit_per_s(snr[row], channel)


# --- collection (eq 3) and fairness (eq 6) -------------------------------------------------------------------

@compiled
def select_nearest(squared_m2, holding, chosen):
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
def collect_uv(uv_m, collect_s, poi_position_m, remaining_mbit, collected_mbit, dropped_mbit,
               radius_m, channel, squared_m2, holding, chosen):
    """Eq 3 for one active UV at ``uv_m`` (3,) of one env, whose per-PoI arrays (P,) it updates in place;
    ``squared_m2``, ``holding`` (P,) and ``chosen`` (n_serviced,) are scratch. Returns the Mbit it
    collected and dropped and how many PoIs it served (see :func:`~disastervc.common.sim.physics.collect_one_uv`)."""
    radius_m2 = radius_m * radius_m
    for poi in range(poi_position_m.shape[0]):
        dx = poi_position_m[poi, 0] - uv_m[0]
        dy = poi_position_m[poi, 1] - uv_m[1]
        dz = poi_position_m[poi, 2] - uv_m[2]
        squared_m2[poi] = dx * dx + dy * dy + dz * dz
        holding[poi] = squared_m2[poi] <= radius_m2 and remaining_mbit[poi] > 0.0
    count = select_nearest(squared_m2, holding, chosen)
    share_s = collect_s / max(count, 1)
    got_total, lost_total = 0.0, 0.0
    for slot in range(count):
        poi = chosen[slot]
        distance, elevation = link_geometry(uv_m[0] - poi_position_m[poi, 0], uv_m[1] - poi_position_m[poi, 1],
                                            uv_m[2] - poi_position_m[poi, 2])
        snr = snr_db(distance, elevation, channel)
        available = remaining_mbit[poi]
        amount = min(available, rate_mbit_per_s(snr, channel) * share_s)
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
def collect_env(uv_position_m, collect_s, active, poi_position_m, remaining_mbit, collected_mbit, dropped_mbit,
                radius_m, n_serviced, channel, collected_out, dropped_out):
    """Eq 3 for the UVs (U, 3) of one env in index order (an earlier UV empties a shared PoI first)."""
    n_pois = poi_position_m.shape[0]
    squared_m2, holding = np.empty(n_pois), np.empty(n_pois, dtype=np.bool_)
    chosen = np.empty(min(n_serviced, n_pois), dtype=np.int64)
    for uv in range(uv_position_m.shape[0]):
        if active[uv]:
            collected_out[uv], dropped_out[uv], _ = collect_uv(
                uv_position_m[uv], collect_s[uv], poi_position_m, remaining_mbit, collected_mbit, dropped_mbit,
                radius_m, channel, squared_m2, holding, chosen)
        else:
            collected_out[uv], dropped_out[uv] = 0.0, 0.0


@compiled
def collect_envs(uv_position_m, collect_s, active, poi_position_m, remaining_mbit, collected_mbit, dropped_mbit,
                 radius_m, n_serviced, channel, collected_out, dropped_out):
    for env in range(uv_position_m.shape[0]):
        collect_env(uv_position_m[env], collect_s[env], active[env], poi_position_m, remaining_mbit[env],
                    collected_mbit[env], dropped_mbit[env], radius_m, n_serviced, channel, collected_out[env],
                    dropped_out[env])


@compiled
def jain_index(collected_mbit, data_mbit):
    """Eq 6 on the fractions collected_mbit / data_mbit (P,): (sum x)^2 / (P sum x^2); 0 where nothing
    was served."""
    total, squares = 0.0, 0.0
    for poi in range(collected_mbit.shape[0]):
        fraction = collected_mbit[poi] / data_mbit[poi]
        total += fraction
        squares += fraction * fraction
    return total * total / (collected_mbit.shape[0] * squares) if squares > 0.0 else 0.0


@compiled
def jain_rows(fractions, out):
    ones = np.ones(fractions.shape[1])
    for row in range(fractions.shape[0]):
        out[row] = jain_index(fractions[row], ones)


@compiled
def select_rows(squared_m2, holding, chosen, served):
    for row in range(squared_m2.shape[0]):
        count = select_nearest(squared_m2[row], holding[row], chosen[row])
        for slot in range(chosen.shape[1]):
            served[row, slot] = slot < count
            if slot >= count:
                chosen[row, slot] = 0


@compiled
def collect_one_uv_rows(uv_position_m, collect_s, active, poi_position_m, remaining_mbit, collected_mbit,
                        dropped_mbit, radius_m, n_serviced, channel, collected_out, dropped_out,
                        count_out):
    n_pois = poi_position_m.shape[0]
    squared_m2, holding = np.empty(n_pois), np.empty(n_pois, dtype=np.bool_)
    chosen = np.empty(min(n_serviced, n_pois), dtype=np.int64)
    for env in range(uv_position_m.shape[0]):
        if active[env]:
            collected_out[env], dropped_out[env], count_out[env] = collect_uv(
                uv_position_m[env], collect_s[env], poi_position_m, remaining_mbit[env], collected_mbit[env],
                dropped_mbit[env], radius_m, channel, squared_m2, holding, chosen)


# --- one slot (section 3.1, eq 9) ----------------------------------------------------------------------------

@compiled
def move_uv(position_m, move, displacement_m, length_m, workzone_m, box_min, box_max, column_m, last, boxes,
            target_m):
    """Where move ``move`` takes a UV at ``position_m`` (written into ``target_m``), its length, and
    whether it is refused: it leaves the workzone or crosses an obstacle."""
    for axis in range(3):
        target_m[axis] = position_m[axis] + displacement_m[move, axis]
    refused = not point_inside_workzone(target_m, workzone_m)
    if not refused and box_min.shape[0]:
        refused = segment_hits_listed(position_m, target_m, box_min, box_max, column_m, last, boxes)
    return length_m[move], refused


@compiled
def efficiency_term(collected_mbit, dropped_mbit, energy_kj):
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
    """One slot of N envs (section 3.1): every UV moves (or is refused) and pays (section 3.1.3), then the
    UVs collect (eq 3) in index order, then eq 9 scores the slot. The state arrays are updated in place
    and the slot's quantities written into the outputs (see SimCore.step and SlotResult). ``actions``
    (N, U, 3) are (polar, azimuth, distance) indices; ``action_weights`` (3,) flattens them into rows of
    the move table."""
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
            length, refused = move_uv(position_m, move, displacement_m, length_m, workzone_m, box_min,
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
                collected_mbit[env, uv], dropped_mbit[env, uv], _ = collect_uv(
                    uv_position_m[env, uv], collect_s[uv], poi_position_m, remaining_mbit[env],
                    collected_poi_mbit[env], dropped_poi_mbit[env], radius_m, channel, squared_m2, holding, chosen)
        kappa[env] = jain_index(collected_poi_mbit[env], poi_data_mbit)
        efficiency[env] = efficiency_term(collected_mbit[env], dropped_mbit[env], energy_kj[env]) * kappa[env]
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
