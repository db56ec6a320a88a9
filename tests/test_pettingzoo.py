"""The PettingZoo parallel env: API conformance, agreement with the Gymnasium env, per-UV termination."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from disastervc.common.sim import DisasterSimEnv, parallel_env


def test_parallel_api_test_passes() -> None:
    # the tiny scene's T = 60 is reached within num_cycles, so the episode-end checks run too
    parallel_api_test(parallel_env(scene="tiny"), num_cycles=100)


def test_parallel_seed_test_passes() -> None:
    parallel_seed_test(lambda: parallel_env(scene="tiny", T=20), num_cycles=30)


def test_agents_spaces_and_reset() -> None:
    env = parallel_env(scene="tiny", n_azimuth=4)
    assert env.possible_agents == ["uv_0", "uv_1"]
    assert env.agents == []
    observations, infos = env.reset(seed=0)
    assert env.agents == ["uv_0", "uv_1"]
    gym_env = DisasterSimEnv("tiny", n_azimuth=4)
    expected, _ = gym_env.reset(seed=0)
    for agent in env.agents:
        assert env.action_space(agent) == gym_env.action_space.__class__(np.array([5, 4, 5]))
        assert env.observation_space(agent) == gym_env.observation_space
        np.testing.assert_array_equal(observations[agent], expected)
        assert infos[agent]["uv_index"] == int(agent[-1])
        assert infos[agent]["zeta"] == 0.0
    assert observations["uv_0"] is not observations["uv_1"]
    np.testing.assert_array_equal(env.state(), expected)


def test_same_episode_as_gymnasium_env() -> None:
    env = parallel_env(scene="tiny")
    gym_env = DisasterSimEnv("tiny")
    env.reset(seed=0)
    gym_env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(25):
        joint = rng.integers(0, [5, 8, 5, 5, 8, 5])
        observations, rewards, terminations, truncations, infos = env.step(
            {"uv_0": joint[:3], "uv_1": joint[3:]})
        expected_obs, reward, _, _, info = gym_env.step(joint)
        for agent in ("uv_0", "uv_1"):
            np.testing.assert_array_equal(observations[agent], expected_obs)
            assert rewards[agent] == reward
            assert infos[agent]["xi"] == info["xi"]
            assert infos[agent]["reward_penalty"] == info["reward_penalty"]


def test_depleted_uv_terminates_alone_then_the_rest_truncate() -> None:
    env = parallel_env(scene="tiny")
    env.reset(seed=0)
    long_horizontal, hover = np.array([2, 0, 4]), np.array([0, 0, 0])
    steps, first_out = 0, None
    while env.agents:
        actions = {"uv_0": long_horizontal if steps % 2 == 0 else np.array([2, 4, 4])}
        if "uv_1" in env.agents:
            actions["uv_1"] = hover
        actions = {agent: action for agent, action in actions.items() if agent in env.agents}
        _, rewards, terminations, truncations, _ = env.step(actions)
        steps += 1
        if first_out is None and (terminations.get("uv_0") or truncations.get("uv_0")):
            first_out = steps
            assert terminations["uv_0"] and not truncations["uv_0"]
            assert not terminations["uv_1"] and "uv_1" in env.agents and "uv_0" not in env.agents
    # uv_0 flew back and forth until its energy ran out; uv_1 hovered on until T = 60
    assert first_out is not None and first_out < 60
    assert steps == 60
    assert set(rewards) == {"uv_1"} and truncations == {"uv_1": True} and terminations == {"uv_1": False}


def test_bad_actions_are_refused() -> None:
    env = parallel_env(scene="tiny")
    env.reset()
    with pytest.raises(ValueError, match="no action for live agents"):
        env.step({"uv_0": np.array([0, 0, 0])})
    with pytest.raises(ValueError, match="unknown agents"):
        env.step(dict.fromkeys(["uv_0", "uv_1", "uv_9"], np.zeros(3, dtype=int)))
    with pytest.raises(ValueError, match="outside"):
        env.step({"uv_0": np.array([0, 8, 0]), "uv_1": np.zeros(3, dtype=int)})


def test_render_returns_an_image() -> None:
    env = parallel_env(scene="tiny", render_mode="rgb_array")
    env.reset()
    env.step({"uv_0": np.array([2, 0, 4]), "uv_1": np.array([2, 2, 4])})
    image = env.render()
    assert image is not None and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
