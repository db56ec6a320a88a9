"""Adaptive reward scaling (common/algos/normalization.py) against slow NumPy references, and its use
by the learner."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from disastervc.common.algos.config import make_algo_config
from disastervc.common.algos.learner import Learner
from disastervc.common.algos.normalization import ReturnScale, partial_discounted_returns
from disastervc.common.algos.policy import ActorPolicy
from disastervc.common.sim.batched import BatchedDisasterSim
from disastervc.common.training.rollout import RolloutWorker

SMALL = {"unroll_length": 5, "batch_size": 10, "conv_channels": (8, 16), "fc_width": 32, "pc_channels": 8}


def reference_partial_returns(rewards: np.ndarray, discounts: np.ndarray) -> np.ndarray:
    """G_t = sum_{k >= t} (prod_{t <= j < k} discounts_j) r_k, summed term by term."""
    T, B = rewards.shape
    out = np.zeros((T, B))
    for b in range(B):
        for t in range(T):
            weight = 1.0
            for k in range(t, T):
                out[t, b] += weight * rewards[k, b]
                weight *= discounts[k, b]
    return out


def test_partial_returns_match_the_reference_and_stop_at_episode_ends():
    rng = np.random.default_rng(0)
    rewards = rng.normal(size=(7, 3))
    discounts = 0.9 * (rng.random((7, 3)) > 0.3)
    got = partial_discounted_returns(torch.tensor(rewards), torch.tensor(discounts)).numpy()
    np.testing.assert_allclose(got, reference_partial_returns(rewards, discounts), rtol=1e-12)
    one_episode_end = np.full((4, 1), 0.5)
    one_episode_end[1] = 0.0  # the episode ends after step 1: G_1 = r_1, G_0 = r_0 + 0.5 r_1
    got = partial_discounted_returns(torch.ones(4, 1, dtype=torch.float64), torch.tensor(one_episode_end))
    np.testing.assert_allclose(got.numpy().ravel(), [1.5, 1.0, 1.5, 1.0])


def test_return_scale_is_the_bias_corrected_rms_and_respects_its_floor():
    rng = np.random.default_rng(1)
    scale = ReturnScale(decay=0.9, floor=1e-3)
    assert scale.scale == 1e-3  # nothing seen yet
    batches = [rng.normal(scale=s, size=(5, 4)) for s in (10.0, 1.0, 0.1)]
    discounts = np.full((5, 4), 0.99)
    squares = [float((reference_partial_returns(r, discounts) ** 2).mean()) for r in batches]
    for rewards in batches:
        scale.update(torch.tensor(rewards), torch.tensor(discounts))
    weights = np.array([0.9 ** 2, 0.9, 1.0]) * 0.1
    expected = math.sqrt(float(np.dot(weights, squares)) / (1.0 - 0.9 ** 3))
    assert scale.scale == pytest.approx(expected, rel=1e-9)
    silent = ReturnScale(decay=0.5, floor=0.25)
    silent.update(torch.zeros(3, 2), torch.ones(3, 2))
    assert silent.scale == 0.25  # an all-zero stream is divided by the floor, not by 0
    restored = ReturnScale(decay=0.9, floor=1e-3)
    restored.load_state_dict(scale.state_dict())
    assert restored.scale == scale.scale


@pytest.mark.parametrize(("decay", "floor"), [(1.0, 0.1), (-0.1, 0.1), (0.5, 0.0), (0.5, math.inf)])
def test_return_scale_rejects_bad_settings(decay, floor):
    with pytest.raises(ValueError):
        ReturnScale(decay=decay, floor=floor)


@pytest.mark.usefixtures("one_torch_thread")
def test_learner_divides_rewards_by_the_running_scale():
    """Multiplying every reward by 1000 changes no loss with normalisation (the value head sees the
    same targets), and does without it: the normalised learner is invariant to the reward's unit."""
    torch.manual_seed(0)
    envs = BatchedDisasterSim("tiny", n_envs=2, T=4)
    config = make_algo_config("ca2c", **SMALL)
    learners = [Learner(config, envs.obs_shape, envs.n_uvs, envs.action_dims) for _ in range(2)]
    learners[1].model.load_state_dict(learners[0].model.state_dict())
    policy = ActorPolicy(envs.obs_shape, envs.n_uvs, envs.action_dims, config)
    policy.load_weights(*learners[0].publish_weights())
    batch, _, _ = RolloutWorker(envs, policy, config.unroll_length, seed=0).collect()
    assert batch.dones.any() and np.abs(batch.rewards).max() > 0
    loud = type(batch)(**{**batch.arrays(), "rewards": batch.rewards * np.float32(1000.0)})
    quiet_stats, loud_stats = learners[0].update(batch), learners[1].update(loud)
    assert loud_stats.return_scale == pytest.approx(1000.0 * quiet_stats.return_scale, rel=1e-4)
    assert loud_stats.value_loss == pytest.approx(quiet_stats.value_loss, rel=1e-3)
    assert loud_stats.policy_loss == pytest.approx(quiet_stats.policy_loss, rel=1e-3)
    raw = Learner(dataclasses.replace(config, reward_normalization=False), envs.obs_shape, envs.n_uvs,
                  envs.action_dims)
    raw.model.load_state_dict(learners[0].model.state_dict())
    raw_stats = raw.update(loud)
    assert raw_stats.return_scale == 1.0
    assert raw_stats.value_loss > 1e3 * quiet_stats.value_loss
    assert learners[1].state_dict()["return_scale"]["batches"] == 1
