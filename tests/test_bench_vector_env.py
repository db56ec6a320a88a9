"""bench/vector_env.py: RLlib's side of the race steps the same core as our actors, and must give exactly
the episodes of separate DisasterSimEnvs under gymnasium's own next-step autoreset."""

import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from vector_env import VectorDisasterSim  # noqa: E402

from disastervc.common.sim.env import DisasterSimEnv  # noqa: E402


@pytest.mark.parametrize("params", [{}, {"e0_kj": 12.0}], ids=["truncations", "terminations-too"])
def test_the_vector_env_equals_separate_envs_under_next_step_autoreset(params, tmp_path):
    n_envs, steps = 3, 140  # tiny has T = 60: two episodes and part of a third per env
    reference = gym.vector.SyncVectorEnv([lambda: DisasterSimEnv("tiny", **params) for _ in range(n_envs)],
                                         autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)
    ours = VectorDisasterSim("tiny", n_envs, episode_log=tmp_path / "episodes.jsonl", **params)
    assert ours.single_observation_space == reference.single_observation_space
    assert ours.single_action_space == reference.single_action_space
    expected_obs, _ = reference.reset(seed=0)
    obs, infos = ours.reset(seed=0)
    np.testing.assert_array_equal(obs, expected_obs)
    rng = np.random.default_rng(1)
    ended = terminated = 0
    for _ in range(steps):
        actions = rng.integers(0, ours.single_action_space.nvec, size=(n_envs, len(ours.single_action_space.nvec)))
        expected = reference.step(actions)
        got = ours.step(actions)
        np.testing.assert_array_equal(got[0], expected[0])
        np.testing.assert_allclose(got[1], expected[1], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(got[2], expected[2])
        np.testing.assert_array_equal(got[3], expected[3])
        done = expected[2] | expected[3]
        if done.any():
            np.testing.assert_allclose(got[4]["xi"][done], expected[4]["xi"][done], rtol=1e-12)
            assert got[4]["_xi"].tolist() == done.tolist()
        else:
            assert got[4] == {}  # infos only at an episode's end
        ended += int(done.sum())
        terminated += int(expected[2].sum())
    # with 12 kJ the UVs run dry within a few slots: episodes end by termination, at different slots
    assert (terminated > 2 * n_envs) if params else (terminated == 0 and ended == 2 * n_envs)
    lines = [json.loads(text) for text in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert len(lines) == ended >= 2 * n_envs and all({"time", "xi", "zeta"} <= set(line) for line in lines)
    reference.close()
