"""DisasterSim as a Gymnasium env: registration, the checker, determinism, the observation encoding."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import disastervc.common.sim as sim
from disastervc.common.sim.observation import OBSTACLE_VALUE, cube_index, decode_uv_cubes, uv_markers


@pytest.mark.parametrize("scene", ["city-earthquake", "tiny"])
def test_passes_the_gymnasium_checker(scene):
    env = gym.make(sim.ENV_ID, scene=scene)
    check_env(env.unwrapped)


def test_make_applies_keyword_params_over_the_scene():
    env = gym.make(sim.ENV_ID, scene="tiny", snr0_db=13.0, T=7)
    assert env.unwrapped.params.snr0_db == 13.0
    assert env.unwrapped.params.T == 7
    assert env.unwrapped.params.e0_kj == 300.0  # from the tiny scene's own params


def test_unknown_keyword_param_is_rejected_by_name():
    with pytest.raises(ValueError, match="unknown parameter 'snr_db'"):
        sim.DisasterSimEnv("tiny", snr_db=3)


def test_spaces_have_the_papers_shapes():
    env = sim.DisasterSimEnv("city-earthquake")
    assert env.observation_space.shape == (2, 10, 50, 50)
    assert env.observation_space.dtype == np.float32
    assert env.action_space.nvec.tolist() == [5, 8, 5, 5, 8, 5]


def rollout(env, seed, steps):
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    frames, rewards = [obs], []
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        frames.append(obs)
        rewards.append(reward)
        if terminated or truncated:
            break
    return np.stack(frames), np.array(rewards)


def test_same_seed_same_episode_through_gym_make():
    first = rollout(gym.make(sim.ENV_ID, scene="tiny"), 11, 40)
    second = rollout(gym.make(sim.ENV_ID, scene="tiny"), 11, 40)
    np.testing.assert_array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])


def test_observation_encodes_obstacles_uvs_energy_and_data():
    env = sim.DisasterSimEnv("tiny")
    obs, _ = env.reset(seed=0)
    shape = env.core.observation.shape_zxy
    channel0 = obs[0].reshape(-1)
    channel1 = obs[1].reshape(-1)
    start_cell = cube_index(env.scene.uv_start_m[0], shape)
    # both UVs start in the same free cube: their markers 1.0 and 0.5 add up, and each reads back
    assert channel0[start_cell] == 1.5
    assert decode_uv_cubes(channel0[start_cell], 2).tolist() == [True, True]
    # a cube inside the first building holds the obstacle value
    assert channel0[cube_index(np.array([70.0, 65.0, 30.0]), shape)] == OBSTACLE_VALUE
    # channel 1: full energy of both UVs at the start cube, plus any PoI data there
    pois_at_start = np.sum(cube_index(env.scene.poi_position_m, shape) == start_cell)
    assert channel1[start_cell] == pytest.approx(2.0 + pois_at_start)
    assert channel1.sum() == pytest.approx(2.0 + env.scene.n_pois)
    # after a slot the data part shrinks by what was collected
    obs, *_ , info = env.step(env.action_space.sample() * 0)
    taken = info["collected_mbit"] / 10.0  # dropped data stays at the PoIs
    energy = info["uv_energy_remaining_kj"].sum() / env.params.e0_kj
    assert obs[1].sum() == pytest.approx(energy + env.scene.n_pois - taken, rel=1e-5)


def test_swapping_two_uvs_changes_the_observation_and_each_marker_reads_back():
    env = sim.DisasterSimEnv("tiny")
    env.reset(seed=0)
    core = env.core
    first, second = np.array([110.0, 30.0, 30.0]), np.array([30.0, 210.0, 50.0])
    shape = core.observation.shape_zxy
    core.uv_position_m[0] = [first, second]
    before = env._observe()
    core.uv_position_m[0] = [second, first]
    after = env._observe()
    assert not np.array_equal(before, after)
    for obs, (uv0, uv1) in ((before, (first, second)), (after, (second, first))):
        present = decode_uv_cubes(obs[0].reshape(-1), 2)  # (cells, U)
        assert np.flatnonzero(present[:, 0]).tolist() == [cube_index(uv0, shape)]
        assert np.flatnonzero(present[:, 1]).tolist() == [cube_index(uv1, shape)]
        assert obs[0].reshape(-1)[cube_index(uv1, shape)] == uv_markers(2)[1]


def test_markers_stay_exact_beside_an_obstacle_for_23_uvs():
    markers = uv_markers(23).astype(np.float32)
    every_subset = np.float32(OBSTACLE_VALUE) + np.cumsum(markers, dtype=np.float32)
    decoded = decode_uv_cubes(every_subset, 23)
    assert np.array_equal(decoded, np.tril(np.ones((23, 23), dtype=bool)))


def test_step_rejects_an_action_outside_the_space():
    env = sim.DisasterSimEnv("tiny")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="outside"):
        env.step([5, 0, 0, 0, 0, 0])
