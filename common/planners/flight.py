"""Flying a PoI visiting order with DisasterSim's own discrete actions.

A planner decides *which* PoIs a UV visits and in what order; :class:`TourFlight` turns that order into
one move per slot. It is a greedy local planner over the env's move table (section 3.1.1's straight
moves, see :func:`disastervc.common.sim.physics.move_table`):

1. Skip every PoI of the order that no longer holds data (collected, dropped, or served by another UV).
2. If some affordable, allowed move ends where the link to the target PoI reaches ``snr0 + margin``
   (eq 2 and eq 3's threshold), take the cheapest such move (among equals, the best link): the slot's
   collection then drains it.
3. Otherwise take the allowed move that ends nearest the target's *hover point* (a few metres straight
   above the PoI, so wall and roof PoIs are approached from the open side), never returning to a
   position already visited for this target (a tabu list, which breaks back-and-forth loops).
4. If no move makes progress (a wall in the way), climb: buildings are boxes standing on the ground,
   so going up clears them; at the ceiling, take the nearest non-tabu move; with none, hover.
5. A target that takes more than ``max_slots_per_target`` slots is given up.

"Allowed" uses the same tests the simulator uses to refuse a move (``inside_workzone`` and
``segment_hits_boxes`` on the same floats), so a flown tour is never penalised for a refused move.
"Affordable" keeps an energy reserve: a move is made only if what is left afterwards still pays for
hovering (beta2 * tau per slot, the cheapest action) until slot T. Once nothing but hovering is
affordable the UV hovers in place to the end of the episode, collecting whatever is in range, and is
never depleted (which eq 9 would penalise) unless even hovering exceeds its budget. When its order is
done the UV hovers too, or, with ``mop_up``, goes on to the nearest PoI still holding data.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from disastervc.common.sim import physics
from disastervc.common.sim.core import SimCore
from disastervc.common.sim.params import SimParams, los_range_at_snr0_m
from disastervc.common.sim.scene import Scene

HOVER_MOVE = 0
"""Flat move index 0 is (polar 0, azimuth 0, distance 0): stay in place."""


@dataclass(frozen=True)
class FlightConfig:
    """How :class:`TourFlight` flies an order of PoIs."""

    hover_height_m: float = 10.0
    """Height of the hover point above each PoI, m; must stay inside the straight-above collection range
    (about 55 m at the paper's defaults, :func:`collection_range_m`)."""
    snr_margin_db: float = 3.0
    """A position counts as "in range" of the target when the link reaches snr0 plus this margin, dB."""
    progress_eps_m: float = 1.0
    """A move closer to the hover point by less than this is no progress; the UV climbs instead, m."""
    max_slots_per_target: int = 40
    """Slots spent chasing one PoI before giving it up (an unreachable or unservable PoI)."""
    tabu_resolution_m: float = 0.5
    """Positions are compared on a grid of this spacing for the tabu list, m."""
    mop_up: bool = True
    """After its own order, chase the nearest PoI still holding data instead of hovering."""

    def __post_init__(self) -> None:
        for name in ("hover_height_m", "snr_margin_db", "progress_eps_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"FlightConfig.{name} must be a finite number >= 0, got {value!r}")
        if self.tabu_resolution_m <= 0:
            raise ValueError(f"FlightConfig.tabu_resolution_m must be positive, got {self.tabu_resolution_m}")
        if isinstance(self.max_slots_per_target, bool) or not isinstance(self.max_slots_per_target, int) \
                or self.max_slots_per_target < 1:
            raise ValueError(f"FlightConfig.max_slots_per_target must be an integer >= 1, "
                             f"got {self.max_slots_per_target!r}")


def collection_range_m(params: SimParams) -> float:
    """Distance straight above a PoI (elevation 90 degrees) at which its snr falls to snr0 (eqs 2, 3):
    :func:`~disastervc.common.sim.params.los_range_at_snr0_m`, the default serviced-set radius."""
    return los_range_at_snr0_m(params)


def hover_points_m(scene: Scene, hover_height_m: float) -> np.ndarray:
    """(P, 3) points ``hover_height_m`` above each PoI, capped at the workzone ceiling."""
    points = scene.poi_position_m.copy()
    points[:, 2] = np.minimum(points[:, 2] + hover_height_m, scene.workzone_m[2])
    return points


def move_cost_kj(params: SimParams, move_length_m: np.ndarray) -> np.ndarray:
    """Energy of one slot per move (section 3.1.3): beta1 per metre flown plus beta2 per second left
    for collection."""
    collect_s = params.tau_s - move_length_m / params.speed_mps
    return params.beta1_kj_per_m * move_length_m + params.beta2_kj_per_s * collect_s


def allowed_moves(position_m: np.ndarray, scene: Scene, move_displacement_m: np.ndarray) -> np.ndarray:
    """(A,) bool: moves from ``position_m`` the simulator would make (the same test as SimCore.step)."""
    start = np.broadcast_to(position_m, move_displacement_m.shape)
    target = position_m + move_displacement_m
    refused = ~physics.inside_workzone(target, scene.workzone_m) | physics.segment_hits_boxes(
        start, target, scene.obstacle_min_m, scene.obstacle_max_m)
    return ~refused


def action_triple(move_index: int, params: SimParams) -> tuple[int, int, int]:
    """Flat move-table row -> (polar, azimuth, distance), inverse of ``SimCore.action_index``."""
    shape = (params.n_polar, params.n_azimuth, params.n_distance)
    polar, azimuth, distance = np.unravel_index(move_index, shape)
    return int(polar), int(azimuth), int(distance)


@dataclass
class TourFlight:
    """Flies one UV along ``order`` (PoI indices), one :meth:`next_move` per slot."""

    uv: int
    order: list[int]
    scene: Scene
    params: SimParams
    config: FlightConfig = field(default_factory=FlightConfig)

    def __post_init__(self) -> None:
        self._hover_m = hover_points_m(self.scene, self.config.hover_height_m)
        self._next = 0  # position in ``order`` of the current or next target
        self._target: int | None = None
        self._slots_on_target = 0
        self._tabu: set[tuple[int, int, int]] = set()
        self._given_up: set[int] = set()

    @property
    def target(self) -> int | None:
        """The PoI being chased now, or None (hovering)."""
        return self._target

    def next_move(self, core: SimCore, row: int = 0) -> int:
        """The flat move index for this UV in env ``row`` of ``core`` for the coming slot."""
        if core.uv_depleted[row, self.uv]:
            return HOVER_MOVE
        position = core.uv_position_m[row, self.uv]
        self._update_target(core.poi_remaining_mbit[row], position)
        if self._target is None:
            return HOVER_MOVE
        self._slots_on_target += 1
        self._tabu.add(self._cell(position))
        affordable = self._affordable(core, row)
        allowed = allowed_moves(position, self.scene, core.move_displacement_m) & affordable
        allowed[HOVER_MOVE] = True  # always allowed; costs beta2 * tau
        return self._choose(position, allowed, core)

    def _update_target(self, remaining_mbit: np.ndarray, position_m: np.ndarray) -> None:
        if self._target is not None and (remaining_mbit[self._target] <= 0.0
                                         or self._slots_on_target >= self.config.max_slots_per_target):
            if remaining_mbit[self._target] > 0.0:
                self._given_up.add(self._target)
            self._target = None
        if self._target is not None:
            return
        while self._next < len(self.order):
            candidate = self.order[self._next]
            self._next += 1
            if remaining_mbit[candidate] > 0.0:
                self._set_target(candidate)
                return
        if self.config.mop_up:
            holding = np.flatnonzero(remaining_mbit > 0.0)
            holding = np.array([p for p in holding if p not in self._given_up], dtype=np.int64)
            if holding.size:
                gap = np.linalg.norm(self.scene.poi_position_m[holding] - position_m, axis=1)
                self._set_target(int(holding[np.argmin(gap)]))

    def _set_target(self, poi: int) -> None:
        self._target = poi
        self._slots_on_target = 0
        self._tabu = set()

    def _affordable(self, core: SimCore, row: int) -> np.ndarray:
        """(A,) bool: moves that leave enough energy to hover until slot T."""
        p = self.params
        slots_after = max(p.T - int(core.slot[row]) - 1, 0)
        reserve_kj = p.beta2_kj_per_s * p.tau_s * slots_after
        left_kj = core.uv_energy_kj[row, self.uv] - move_cost_kj(p, core.move_length_m)
        return left_kj >= reserve_kj

    def _choose(self, position_m: np.ndarray, allowed: np.ndarray, core: SimCore) -> int:
        assert self._target is not None
        ends = position_m + core.move_displacement_m
        poi_m = self.scene.poi_position_m[self._target]
        distance, elevation = physics.link_geometry(ends, poi_m)
        snr = physics.snr_db(distance, elevation, self.params)
        offset_m = ends - poi_m
        within = physics.in_service_range(np.einsum("ij,ij->i", offset_m, offset_m), self.params)
        in_range = allowed & within & (snr >= self.params.snr0_db + self.config.snr_margin_db)
        if in_range.any():  # the cheapest move that collects this slot; among equals the best link
            costs = np.where(in_range, move_cost_kj(self.params, core.move_length_m), np.inf)
            return int(np.lexsort((-snr, costs))[0])
        fresh = allowed & np.array([self._cell(end) not in self._tabu for end in ends])
        if not fresh.any():
            return HOVER_MOVE
        gap = np.linalg.norm(ends - self._hover_m[self._target], axis=1)
        gap_now = float(np.linalg.norm(position_m - self._hover_m[self._target]))
        best = int(np.argmin(np.where(fresh, gap, np.inf)))
        if gap[best] < gap_now - self.config.progress_eps_m:
            return best
        displacement = core.move_displacement_m
        straight_up = (displacement[:, 2] > 0) & (displacement[:, :2] == 0).all(axis=1)
        climbs = fresh & straight_up
        if climbs.any():  # the longest allowed climb
            return int(np.argmax(np.where(climbs, core.move_length_m, -np.inf)))
        return best

    def _cell(self, position_m: np.ndarray) -> tuple[int, int, int]:
        cell = np.floor(position_m / self.config.tabu_resolution_m).astype(np.int64)
        return int(cell[0]), int(cell[1]), int(cell[2])


def flights_action(flights: list[TourFlight], core: SimCore, row: int = 0) -> np.ndarray:
    """The env action (U * 3,) int64, UV-major, of one TourFlight per UV."""
    params = core.params
    triples = [action_triple(flight.next_move(core, row), params) for flight in flights]
    return np.asarray(triples, dtype=np.int64).reshape(-1)
