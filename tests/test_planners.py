"""The non-learning baselines: Random and SP (GA tours flown with the env's discrete moves)."""

from __future__ import annotations

import itertools
import math
import random

import numpy as np
import pytest

from disastervc.common.evaluation import evaluate
from disastervc.common.planners import (
    FlightConfig,
    RandomPolicy,
    SPGAConfig,
    SPGAPolicy,
    assign_pois,
    collection_range_m,
    ga_tour,
    nearest_neighbour_tour,
    tour_length_m,
)
from disastervc.common.planners.flight import action_triple, allowed_moves
from disastervc.common.sim import DisasterSimEnv, SimParams, physics
from disastervc.common.sim.scene import scene_from_dict

SMALL_GA = SPGAConfig(population_size=20, generations=30)


def _points(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    points, start = rng.uniform(0, 1000, (n, 3)), rng.uniform(0, 1000, 3)
    return np.linalg.norm(points - start, axis=1), np.linalg.norm(points[:, None] - points[None], axis=2)


def _run(policy, env: DisasterSimEnv, seed: int) -> tuple[list[np.ndarray], list[dict]]:
    obs, _ = env.reset(seed=seed)
    policy.reset(env.scene, env.params, seed)
    actions, infos, done = [], [], False
    while not done:
        action = policy.act(obs, env)
        actions.append(action.copy())
        obs, _, terminated, truncated, info = env.step(action)
        infos.append(info)
        done = terminated or truncated
    return actions, infos


def _open_scene(pois: list[tuple[list[float], float]], obstacles: list[tuple[list[float], list[float]]],
                start: list[float], **params) -> object:
    """A 600 x 600 x 150 m scene for flight tests; big PoIs so distant low-SNR drops cannot empty them."""
    return scene_from_dict({
        "format": "disastervc-scene/1", "name": "flight-test", "workzone_m": [600, 600, 150],
        "obstacles": [{"min_m": low, "max_m": high} for low, high in obstacles],
        "pois": [{"position_m": p, "data_mbit": d} for p, d in pois],
        "uv_start_m": [start], "params": {"T": 40, "n_serviced": 1, **params}})


# --- tours -------------------------------------------------------------------------------------------

def test_tour_length_matches_a_loop():
    from_start, between = _points(0, 7)
    order = [3, 1, 6, 0, 2, 5, 4]
    expected = from_start[3] + sum(between[a, b] for a, b in itertools.pairwise(order))
    assert tour_length_m(order, from_start, between) == pytest.approx(expected, rel=1e-12)
    assert tour_length_m([], from_start, between) == 0.0


def test_nearest_neighbour_tour_always_takes_the_nearest_unvisited():
    from_start, between = _points(1, 12)
    tour = nearest_neighbour_tour(from_start, between)
    assert sorted(tour) == list(range(12))
    assert tour[0] == int(np.argmin(from_start))
    for i in range(1, len(tour)):
        unvisited = [p for p in range(12) if p not in tour[:i]]
        assert between[tour[i - 1], tour[i]] == min(between[tour[i - 1], p] for p in unvisited)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("n", [3, 9, 30])
def test_ga_tour_is_a_permutation_never_longer_than_nearest_neighbour(seed, n):
    from_start, between = _points(seed, n)
    tour = ga_tour(from_start, between, SMALL_GA, seed=seed)
    assert sorted(tour) == list(range(n))
    nn_length = tour_length_m(nearest_neighbour_tour(from_start, between), from_start, between)
    assert tour_length_m(tour, from_start, between) <= nn_length + 1e-9


def test_ga_improves_on_nearest_neighbour_somewhere_and_finds_the_optimum_of_a_small_case():
    gains = []
    for seed in range(6):
        from_start, between = _points(seed, 20)
        nn = tour_length_m(nearest_neighbour_tour(from_start, between), from_start, between)
        gains.append(nn - tour_length_m(ga_tour(from_start, between, SMALL_GA, seed), from_start, between))
    assert max(gains) > 1.0
    from_start, between = _points(7, 6)
    best = min(tour_length_m(list(p), from_start, between) for p in itertools.permutations(range(6)))
    found = ga_tour(from_start, between, SPGAConfig(population_size=40, generations=60), seed=0)
    assert tour_length_m(found, from_start, between) == pytest.approx(best)


def test_ga_is_deterministic_and_leaves_the_global_random_state_alone():
    from_start, between = _points(3, 25)
    random.seed(1234)
    state = random.getstate()
    first = ga_tour(from_start, between, SMALL_GA, seed=5)
    assert random.getstate() == state
    assert ga_tour(from_start, between, SMALL_GA, seed=5) == first
    assert any(ga_tour(from_start, between, SMALL_GA, seed=s) != first for s in range(6, 12))


@pytest.mark.parametrize("bad", [{"population_size": 1}, {"generations": -1}, {"elite_count": 60},
                                 {"crossover_prob": 1.5}, {"mutation_indpb": -0.1}, {"seed": 1.5},
                                 {"population_size": True}])
def test_spga_config_rejects_bad_values(bad):
    with pytest.raises(ValueError, match="SPGAConfig"):
        SPGAConfig(**bad)


def test_flight_config_rejects_bad_values():
    with pytest.raises(ValueError, match="max_slots_per_target"):
        FlightConfig(max_slots_per_target=0)
    with pytest.raises(ValueError, match="hover_height_m"):
        FlightConfig(hover_height_m=-1.0)


def test_assign_pois_gives_balanced_contiguous_angular_sectors():
    angles = np.linspace(-np.pi, np.pi, 17, endpoint=False) + 0.05
    xy = np.stack([500 + 200 * np.cos(angles), 500 + 200 * np.sin(angles)], axis=1)
    groups = assign_pois(xy, np.array([[500.0, 500.0], [500.0, 500.0], [500.0, 500.0]]))
    assert sorted(sum(groups, [])) == list(range(17))
    assert sorted(len(g) for g in groups) == [5, 6, 6]
    for group in groups:  # evenly spaced on a circle: a sector is a run of consecutive indices mod 17
        ordered = sorted(group, key=lambda i: (i - group[0]) % 17)
        steps = {(b - a) % 17 for a, b in itertools.pairwise(ordered)}
        assert steps == {1}


def test_assign_pois_gives_each_distinct_start_the_nearby_sector():
    xy = np.array([[100.0, 500.0], [120.0, 480.0], [900.0, 500.0], [880.0, 520.0]])
    groups = assign_pois(xy, np.array([[850.0, 500.0], [150.0, 500.0]]))
    assert sorted(groups[0]) == [2, 3] and sorted(groups[1]) == [0, 1]


# --- flight --------------------------------------------------------------------------------------------

def test_collection_range_is_where_snr_straight_above_reaches_snr0():
    for snr0 in (13.0, 15.0, 17.0):
        params = SimParams(snr0_db=snr0)
        range_m = collection_range_m(params)
        snr = physics.snr_db(np.array([range_m]), np.array([90.0]), params)
        assert snr[0] == pytest.approx(snr0, abs=1e-9)
    assert 50.0 < collection_range_m(SimParams()) < 60.0


def test_allowed_moves_agree_with_the_simulator():
    env = DisasterSimEnv("tiny")
    env.reset(seed=0)
    core, params = env.core, env.params
    rng = np.random.default_rng(0)
    for _ in range(30):
        core.reset(np.ones(1, dtype=bool))
        core.uv_position_m[0, 0] = rng.uniform([0, 0, 0], env.scene.workzone_m)
        allowed = allowed_moves(core.uv_position_m[0, 0], env.scene, core.move_displacement_m)
        for move in rng.choice(len(allowed), 8, replace=False):
            saved = core.uv_position_m.copy()
            actions = np.zeros((1, 2, 3), dtype=np.int64)
            actions[0, 0] = action_triple(int(move), params)
            blocked = core.step(actions).blocked[0, 0]
            assert blocked == (not allowed[move] and core.move_length_m[move] > 0)
            core.uv_position_m[:] = saved


@pytest.mark.parametrize("scene", ["tiny", "city-earthquake"])
def test_spga_never_makes_a_refused_move_nor_runs_dry(scene):
    env = DisasterSimEnv(scene)
    _, infos = _run(SPGAPolicy(SMALL_GA), env, seed=0)
    assert len(infos) == env.params.T
    assert not any(info["uv_blocked"].any() for info in infos)
    assert not any(info["uv_newly_depleted"].any() for info in infos)
    assert infos[-1]["zeta"] > 0.0


def test_flight_climbs_over_a_wall_and_collects_behind_it():
    wall = ([280.0, 0.0, 0.0], [320.0, 600.0, 110.0])
    scene = _open_scene([([500.0, 300.0, 0.0], 5000.0)], [wall], start=[100.0, 300.0, 20.0])
    env = DisasterSimEnv(scene)
    _, infos = _run(SPGAPolicy(SMALL_GA), env, seed=0)
    assert not any(info["uv_blocked"].any() for info in infos)
    assert max(position[0, 2] for position in env.trajectory_m) > 110.0  # went over, not through
    assert infos[-1]["collected_mbit"] > 1000.0


def test_flight_keeps_an_energy_reserve_and_hovers_at_the_end():
    pois = [([550.0, 550.0, 0.0], 5000.0), ([50.0, 550.0, 0.0], 5000.0), ([550.0, 50.0, 0.0], 5000.0)]
    params = {"e0_kj": 40.0, "T": 40}  # hovering 40 slots costs 20 kJ: about two full moves to spend
    env = DisasterSimEnv(_open_scene(pois, [], start=[300.0, 300.0, 50.0], **params))
    _, infos = _run(SPGAPolicy(SMALL_GA), env, seed=0)
    assert not any(info["uv_newly_depleted"].any() for info in infos)
    assert infos[-1]["uv_energy_remaining_kj"][0] >= -1e-9
    assert infos[-1]["energy_kj"] > 30.0  # it did spend its budget on moves
    positions = np.asarray(env.trajectory_m)[:, 0]
    assert np.linalg.norm(positions[-1] - positions[0]) > 50.0
    assert np.all(positions[-10:] == positions[-1])  # the end of the episode is spent hovering


def test_spga_is_deterministic_for_a_seed():
    env = DisasterSimEnv("tiny")
    first_actions, first_infos = _run(SPGAPolicy(SMALL_GA), env, seed=3)
    again_actions, again_infos = _run(SPGAPolicy(SMALL_GA), env, seed=3)
    assert all(np.array_equal(a, b) for a, b in zip(first_actions, again_actions, strict=True))
    for key in ("zeta", "sigma", "kappa", "xi", "energy_kj"):
        assert first_infos[-1][key] == again_infos[-1][key]


# --- random ------------------------------------------------------------------------------------------

def test_random_policy_is_uniform_valid_and_deterministic():
    env = DisasterSimEnv("tiny")
    policy = RandomPolicy()
    obs, _ = env.reset(seed=0)
    policy.reset(env.scene, env.params, seed=11)
    draws = np.array([policy.act(obs, env) for _ in range(4000)])
    assert all(env.action_space.contains(d) for d in draws[:50])
    assert draws.shape == (4000, 6)
    for column, size in enumerate(env.action_space.nvec):
        counts = np.bincount(draws[:, column], minlength=size)
        assert counts.size == size and np.all(np.abs(counts / 4000 - 1 / size) < 0.03)
    policy.reset(env.scene, env.params, seed=11)
    assert np.array_equal(np.array([policy.act(obs, env) for _ in range(4000)]), draws)


def test_spga_beats_random_on_tiny():
    random_result = evaluate(RandomPolicy, "tiny", episodes=3, seed=0, progress=False)
    sp_result = evaluate(lambda: SPGAPolicy(SMALL_GA), "tiny", episodes=3, seed=0, progress=False)
    sp_xi, random_xi = sp_result.summary("xi").mean, random_result.summary("xi").mean
    assert math.isfinite(sp_xi) and sp_xi > 3.0 * random_xi + 1e-3
    assert sp_result.summary("zeta").mean > random_result.summary("zeta").mean
    assert sp_result.summary("energy_kj").mean < random_result.summary("energy_kj").mean
