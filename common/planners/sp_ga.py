"""SP: the Shortest Path baseline of section 6.3 ("each UV finds the shortest path by genetic algorithm
(GA) to visit a sequence of PoIs"), with PoIs known a priori.

1. :func:`assign_pois` splits the PoIs among the U UVs by angular sectors around the UVs' mean start
   (every bundled scene starts all UVs at one point, where sectors give each UV its own side of the
   workzone): PoIs are sorted by azimuth, the circle is cut at its widest empty gap so no cluster is
   split by the cut, and the sorted list is split into U runs of equal size (+-1). With distinct
   starts, each run goes to the free UV whose start is nearest the run's centroid.
2. :func:`ga_tour` finds a short open path from the UV's start through its PoIs' hover points (3D
   Euclidean length): a GA over permutations with DEAP's ordered crossover (``cxOrdered``), shuffle
   mutation (``mutShuffleIndexes``) and tournament selection, its population seeded with the
   nearest-neighbour tour and elitism, so the result is never longer than the nearest-neighbour tour.
3. :class:`SPGAPolicy` flies each tour with :class:`~disastervc.common.planners.flight.TourFlight`.

DEAP draws from the global :mod:`random` module; :func:`ga_tour` seeds it for the run and restores
its previous state afterwards, so results are deterministic for a seed and callers' random streams
are untouched (not thread-safe: do not run two GAs at once in one process).
"""

from __future__ import annotations

import random
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
from deap import tools

from disastervc.common.planners.flight import FlightConfig, TourFlight, flights_action, hover_points_m
from disastervc.common.sim.env import DisasterSimEnv
from disastervc.common.sim.params import SimParams
from disastervc.common.sim.scene import Scene


@dataclass(frozen=True)
class SPGAConfig:
    """The GA of the SP baseline."""

    population_size: int = 60
    """Tours per generation."""
    generations: int = 150
    """Generations per UV and episode."""
    crossover_prob: float = 0.8
    """Probability that a pair of selected tours is recombined by ordered crossover."""
    mutation_prob: float = 0.3
    """Probability that a tour is mutated by index shuffling."""
    mutation_indpb: float = 0.05
    """Per-position probability of a swap within a mutated tour."""
    tournament_size: int = 3
    """Tours per selection tournament."""
    elite_count: int = 2
    """Best tours copied unchanged into the next generation (elitism: the best never gets worse)."""
    seed: int | None = None
    """GA seed; None uses the episode seed given to :meth:`SPGAPolicy.reset`."""
    flight: FlightConfig = field(default_factory=FlightConfig)
    """How tours are flown."""

    def __post_init__(self) -> None:
        for name, low in (("population_size", 2), ("generations", 0), ("tournament_size", 1),
                          ("elite_count", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"SPGAConfig.{name} must be an integer >= {low}, got {value!r}")
        if self.elite_count >= self.population_size:
            raise ValueError(f"SPGAConfig.elite_count ({self.elite_count}) must be below population_size "
                             f"({self.population_size}) or nothing new is ever tried")
        for name in ("crossover_prob", "mutation_prob", "mutation_indpb"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"SPGAConfig.{name} must be a probability in [0, 1], got {value!r}")
        if self.seed is not None and (isinstance(self.seed, bool) or not isinstance(self.seed, int)):
            raise ValueError(f"SPGAConfig.seed must be an integer or None, got {self.seed!r}")


def assign_pois(poi_xy_m: np.ndarray, uv_start_xy_m: np.ndarray) -> list[list[int]]:
    """Split PoIs (P, 2) among UVs (U, 2) by balanced angular sectors; returns U lists of PoI indices."""
    n_uvs = uv_start_xy_m.shape[0]
    centre = uv_start_xy_m.mean(axis=0)
    offset = poi_xy_m - centre
    angle = np.arctan2(offset[:, 1], offset[:, 0])
    order = np.argsort(angle, kind="stable")
    if order.size > 1:
        sorted_angle = angle[order]
        gaps = np.diff(np.append(sorted_angle, sorted_angle[0] + 2.0 * np.pi))
        order = np.roll(order, -(int(np.argmax(gaps)) + 1))  # start right after the widest gap
    runs = [run.tolist() for run in np.array_split(order, n_uvs)]
    if np.allclose(uv_start_xy_m, uv_start_xy_m[0]):
        return runs
    groups: list[list[int]] = [[] for _ in range(n_uvs)]
    free = list(range(n_uvs))
    for run in runs:
        centroid = poi_xy_m[run].mean(axis=0) if run else centre
        uv = min(free, key=lambda u: float(np.linalg.norm(uv_start_xy_m[u] - centroid)))
        free.remove(uv)
        groups[uv] = run
    return groups


def tour_length_m(order: list[int], from_start_m: np.ndarray, between_m: np.ndarray) -> float:
    """Open path length: start -> order[0] -> ... -> order[-1]; from_start_m (n,), between_m (n, n)."""
    if not order:
        return 0.0
    index = np.asarray(order)
    return float(from_start_m[index[0]] + between_m[index[:-1], index[1:]].sum())


def nearest_neighbour_tour(from_start_m: np.ndarray, between_m: np.ndarray) -> list[int]:
    """Greedy open tour: from the start, always on to the nearest unvisited point (ties: lowest index)."""
    n = from_start_m.shape[0]
    if n == 0:
        return []
    visited = np.zeros(n, dtype=bool)
    current = int(np.argmin(from_start_m))
    tour = [current]
    visited[current] = True
    for _ in range(n - 1):
        current = int(np.argmin(np.where(visited, np.inf, between_m[current])))
        tour.append(current)
        visited[current] = True
    return tour


class _Tour(list):
    """A permutation with a DEAP-style ``fitness`` attribute (negative length: larger is better), so
    ``tools.selTournament`` can rank it without global ``deap.creator`` classes."""

    fitness: float


@contextmanager
def _seeded_global_random(seed: int) -> Iterator[None]:
    saved = random.getstate()
    random.seed(seed)
    try:
        yield
    finally:
        random.setstate(saved)


def ga_tour(from_start_m: np.ndarray, between_m: np.ndarray, config: SPGAConfig, seed: int) -> list[int]:
    """A short open tour by GA, never longer than :func:`nearest_neighbour_tour` (elitism from it)."""
    start = nearest_neighbour_tour(from_start_m, between_m)
    n = len(start)
    if n <= 2:  # one or two orders only: try them all
        candidates = [start, start[::-1]]
        return min(candidates, key=lambda t: tour_length_m(t, from_start_m, between_m))

    def scored(tour: list[int]) -> _Tour:
        individual = _Tour(tour)
        individual.fitness = -tour_length_m(individual, from_start_m, between_m)
        return individual

    with _seeded_global_random(seed):
        population = [scored(start)] + [scored(random.sample(range(n), n))
                                        for _ in range(config.population_size - 1)]
        for _ in range(config.generations):
            population = _next_generation(population, config, scored)
    best = max(population, key=lambda t: t.fitness)
    return list(best)


def _next_generation(population: list[_Tour], config: SPGAConfig,
                     scored: Callable[[list[int]], _Tour]) -> list[_Tour]:
    ranked = sorted(population, key=lambda t: t.fitness, reverse=True)
    elites = ranked[:config.elite_count]
    chosen = tools.selTournament(population, len(population) - config.elite_count, config.tournament_size)
    children = [list(t) for t in chosen]
    for i in range(1, len(children), 2):
        if random.random() < config.crossover_prob:
            tools.cxOrdered(children[i - 1], children[i])
    for child in children:
        if random.random() < config.mutation_prob:
            tools.mutShuffleIndexes(child, config.mutation_indpb)
    return elites + [scored(child) for child in children]


def plan_tours(scene: Scene, params: SimParams, config: SPGAConfig, seed: int) -> list[list[int]]:
    """One PoI visiting order per UV (global PoI indices): sectors, then a GA per UV."""
    del params  # the tour length is purely geometric; kept for a uniform planner signature
    hover_m = hover_points_m(scene, config.flight.hover_height_m)
    groups = assign_pois(scene.poi_position_m[:, :2], scene.uv_start_m[:, :2])
    tours = []
    for uv, group in enumerate(groups):
        points = hover_m[group]
        from_start = np.linalg.norm(points - scene.uv_start_m[uv], axis=1)
        between = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)
        local = ga_tour(from_start, between, config, seed=seed * 1_000 + uv)
        tours.append([group[i] for i in local])
    return tours


class SPGAPolicy:
    """The SP baseline as an evaluation policy: plans at :meth:`reset`, flies at :meth:`act`."""

    def __init__(self, config: SPGAConfig | None = None) -> None:
        self.config = config if config is not None else SPGAConfig()
        self.tours: list[list[int]] = []
        self._flights: list[TourFlight] = []

    def reset(self, scene: Scene, params: SimParams, seed: int) -> None:
        ga_seed = self.config.seed if self.config.seed is not None else seed
        self.tours = plan_tours(scene, params, self.config, ga_seed)
        self._flights = [TourFlight(uv, tour, scene, params, self.config.flight)
                         for uv, tour in enumerate(self.tours)]

    def act(self, obs: np.ndarray, env: DisasterSimEnv) -> np.ndarray:
        del obs  # model-based: reads the exact state
        if not self._flights:
            raise RuntimeError("SPGAPolicy.act called before reset")
        return flights_action(self._flights, env.core)
