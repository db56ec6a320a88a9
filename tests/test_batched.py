"""BatchedDisasterSim: same trajectories as N separate DisasterSimEnvs, autoreset, buffers, errors."""

from __future__ import annotations

import numpy as np
import pytest

from disastervc.common.sim import BatchedDisasterSim, DisasterSimEnv
from disastervc.common.sim.batched import FinishedEpisode


def _actions_for(rng: np.random.Generator, n_envs: int, n_uvs: int, dims: tuple[int, int, int]) -> np.ndarray:
    """Random actions, but env 0 always flies the longest move so it runs out of energy (terminates)
    while the others mostly reach T (truncate): both kinds of episode end get exercised."""
    actions = rng.integers(0, np.tile(dims, n_uvs), size=(n_envs, 3 * n_uvs))
    actions[0, 2::3] = dims[2] - 1
    actions[0, 0::3] = 2  # horizontal, so the long moves are not all refused at the ceiling
    return actions


def test_batched_matches_separate_envs_with_autoreset() -> None:
    n_envs, n_steps = 4, 150  # tiny has T = 60: every env ends at least twice
    batched = BatchedDisasterSim("tiny", n_envs=n_envs)
    singles = [DisasterSimEnv("tiny") for _ in range(n_envs)]
    obs = batched.reset(seed=0)
    for row, env in enumerate(singles):
        np.testing.assert_array_equal(obs[row], env.reset(seed=0)[0])
    rng = np.random.default_rng(1)
    returns = np.zeros(n_envs)
    lengths = np.zeros(n_envs, dtype=int)
    seen = {"terminated": 0, "truncated": 0}
    for _ in range(n_steps):
        actions = _actions_for(rng, n_envs, batched.n_uvs, batched.action_dims)
        obs, rewards, terminated, truncated, info = batched.step(actions)
        expected_finished = []
        for row, env in enumerate(singles):
            single_obs, reward, term, trunc, single_info = env.step(actions[row])
            assert rewards[row] == reward
            assert terminated[row] == term and truncated[row] == trunc
            assert info.reward_efficiency[row] == single_info["reward_efficiency"]
            assert info.reward_penalty[row] == single_info["reward_penalty"]
            returns[row] += reward
            lengths[row] += 1
            if term or trunc:
                seen["terminated" if term else "truncated"] += 1
                expected_finished.append((row, single_info, returns[row], lengths[row], term))
                single_obs, _ = env.reset()
                returns[row], lengths[row] = 0.0, 0
            np.testing.assert_array_equal(obs[row], single_obs)
        assert [f.env_index for f in info.finished] == [row for row, *_ in expected_finished]
        for finished, expected in zip(info.finished, expected_finished, strict=True):
            _, single_info, ret, length, term = expected
            for name in ("zeta", "sigma", "kappa", "xi", "energy_kj", "collected_mbit", "dropped_mbit"):
                assert getattr(finished, name) == single_info[name], name
            assert finished.episode_return == pytest.approx(ret, rel=1e-12, abs=1e-12)
            assert finished.episode_length == length
            assert finished.terminated == term
    assert seen["terminated"] >= 1 and seen["truncated"] >= 1, seen


def test_autoreset_returns_first_observation_and_zero_slot() -> None:
    batched = BatchedDisasterSim("tiny", n_envs=2, T=3)
    first = batched.reset()
    hover = np.zeros((2, 3 * batched.n_uvs), dtype=np.int64)
    for step in range(1, 3):
        obs, _, _, truncated, info = batched.step(hover)
        assert not truncated.any() and info.finished == []
        np.testing.assert_array_equal(info.slot, [step, step])
    obs, _, terminated, truncated, info = batched.step(hover)
    assert truncated.all() and not terminated.any()
    np.testing.assert_array_equal(obs, first)
    np.testing.assert_array_equal(info.slot, [0, 0])
    assert len(info.finished) == 2 and all(isinstance(f, FinishedEpisode) for f in info.finished)
    assert [f.episode_length for f in info.finished] == [3, 3]
    assert all(f.collected_mbit > 0 and not f.terminated for f in info.finished)


def test_copy_false_returns_the_internal_buffer() -> None:
    fast = BatchedDisasterSim("tiny", n_envs=3, copy=False)
    safe = BatchedDisasterSim("tiny", n_envs=3)
    obs_fast, obs_safe = fast.reset(), safe.reset()
    assert obs_fast.dtype == np.float32 and obs_fast.shape == (3, *fast.obs_shape)
    assert obs_fast is fast.reset()
    assert obs_safe is not safe.reset()
    actions = fast.sample_actions()
    kept = obs_safe.copy()
    stepped_fast = fast.step(actions)[0]
    stepped_safe = safe.step(actions)[0]
    assert stepped_fast is obs_fast
    np.testing.assert_array_equal(stepped_fast, stepped_safe)
    np.testing.assert_array_equal(obs_safe, kept)  # a copy is not overwritten by later steps


def test_spaces_and_shapes_are_those_of_one_env() -> None:
    batched = BatchedDisasterSim("tiny", n_envs=5, n_distance=3)
    env = DisasterSimEnv("tiny", n_distance=3)
    assert batched.observation_space == env.observation_space
    assert batched.action_space == env.action_space
    assert batched.obs_shape == env.observation_space.shape == (2, 5, 15, 15)
    assert batched.action_dims == (5, 8, 3) and batched.n_uvs == 2
    batched.reset(seed=3)
    sampled = batched.sample_actions()
    assert sampled.shape == (5, 6)
    assert all(batched.action_space.contains(row) for row in sampled)
    metrics = batched.metrics()
    np.testing.assert_array_equal(metrics.zeta, np.zeros(5))


def test_accepts_uv_triples_shape() -> None:
    flat = BatchedDisasterSim("tiny", n_envs=2)
    nested = BatchedDisasterSim("tiny", n_envs=2)
    flat.reset()
    nested.reset()
    actions = np.array([[2, 0, 4, 2, 2, 4], [0, 0, 0, 4, 1, 1]])
    np.testing.assert_array_equal(flat.step(actions)[0], nested.step(actions.reshape(2, 2, 3))[0])


@pytest.mark.parametrize(("actions", "message"), [
    (np.zeros((3, 6), dtype=np.int64), "shape"),
    (np.zeros((2, 6)), "integers"),
    (np.array([[0, 0, 0, 0, 0, 5], [0, 0, 0, 0, 0, 0]]), r"actions\[0\]"),
    (np.array([[0, 0, 0, 0, 0, 0], [0, -1, 0, 0, 0, 0]]), r"actions\[1\]"),
])
def test_bad_actions_are_refused(actions: np.ndarray, message: str) -> None:
    batched = BatchedDisasterSim("tiny", n_envs=2)
    batched.reset()
    with pytest.raises(ValueError, match=message):
        batched.step(actions)


@pytest.mark.parametrize("n_envs", [0, -1, True, 2.0])
def test_bad_n_envs_is_refused(n_envs: object) -> None:
    with pytest.raises(ValueError, match="n_envs"):
        BatchedDisasterSim("tiny", n_envs=n_envs)
