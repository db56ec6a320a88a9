"""The loss terms of eqs 12-14 and 16 and the multi-agent categorical policy, against NumPy
references and autograd."""

import math

import numpy as np
import pytest
import torch

from disastervc.common.algos.config import make_algo_config
from disastervc.common.algos.distributions import (
    flat_move_index,
    joint_entropy,
    joint_log_prob,
    sample_actions,
)
from disastervc.common.algos.losses import (
    LossTerms,
    clipped_target_surrogate,
    entropy_bonus,
    pixel_control_loss,
    pixel_control_rewards,
    total_loss,
    value_loss,
)
from disastervc.common.algos.objectives import pixel_control_term
from disastervc.common.sim import SimParams
from disastervc.common.sim.core import SimCore
from disastervc.common.sim.scene import load_scene

DIMS = (5, 8, 5)


def reference_surrogate(learner_logp, behaviour_logp, target_logp, advantages, rho, epsilon):
    total = 0.0
    for lp, bp, tp, a in zip(learner_logp.ravel(), behaviour_logp.ravel(), target_logp.ravel(),
                             advantages.ravel(), strict=True):
        ratio = min(math.exp(bp) / math.exp(tp), rho) * math.exp(lp) / math.exp(bp)
        clipped = min(max(ratio, 1 - epsilon), 1 + epsilon)
        total += min(ratio * a, clipped * a)
    return -total / learner_logp.size


def test_clipped_target_surrogate_matches_eq12_reference():
    rng = np.random.default_rng(0)
    shape = (6, 5)
    learner, behaviour, target = (rng.normal(-3, 0.5, size=shape) for _ in range(3))
    advantages = rng.normal(size=shape)
    got = clipped_target_surrogate(torch.tensor(learner), torch.tensor(behaviour), torch.tensor(target),
                                   torch.tensor(advantages), rho=2.0, epsilon=0.3)
    assert float(got) == pytest.approx(reference_surrogate(learner, behaviour, target, advantages, 2.0, 0.3),
                                       rel=1e-10)


def surrogate_grad(learner_logp: float, advantage: float, behaviour_logp: float = -2.0,
                   target_logp: float = -2.0) -> float:
    learner = torch.tensor([learner_logp], dtype=torch.float64, requires_grad=True)
    loss = clipped_target_surrogate(learner, torch.tensor([behaviour_logp], dtype=torch.float64),
                                    torch.tensor([target_logp], dtype=torch.float64),
                                    torch.tensor([advantage], dtype=torch.float64), rho=2.0, epsilon=0.3)
    loss.backward()
    return float(learner.grad[0])


@pytest.mark.parametrize(("log_ratio", "advantage"), [(math.log(1.5), 1.0), (math.log(0.5), -1.0),
                                                      (math.log(2.5), 0.7), (math.log(0.2), -0.3)])
def test_surrogate_gradient_is_zero_outside_the_trust_region(log_ratio, advantage):
    # ratio above 1 + eps with A > 0, or below 1 - eps with A < 0: the clipped term is the min
    assert surrogate_grad(-2.0 + log_ratio, advantage) == 0.0


@pytest.mark.parametrize(("log_ratio", "advantage"), [(0.0, 1.0), (math.log(1.2), -1.0), (math.log(0.5), 1.0),
                                                      (math.log(1.5), -1.0)])
def test_surrogate_gradient_flows_inside_or_on_the_pessimistic_side(log_ratio, advantage):
    ratio = math.exp(log_ratio)
    # d/dlogp of -(ratio * A) is -ratio * A (mean over one element)
    assert surrogate_grad(-2.0 + log_ratio, advantage) == pytest.approx(-ratio * advantage, rel=1e-10)


def test_surrogate_truncates_the_actor_over_target_ratio_at_rho():
    # pi_act / pi_tar = e^3 > rho = 2: the ratio becomes 2 * pi_theta / pi_act
    learner = torch.tensor([-2.0 - math.log(2.0)], dtype=torch.float64, requires_grad=True)
    loss = clipped_target_surrogate(learner, torch.tensor([-2.0], dtype=torch.float64),
                                    torch.tensor([-5.0], dtype=torch.float64), torch.tensor([1.0]), 2.0, 0.3)
    assert loss.item() == pytest.approx(-1.0)  # ratio 2 * 0.5 = 1 inside the region
    loss.backward()
    assert float(learner.grad[0]) == pytest.approx(-1.0)


def reference_log_softmax(row):
    shifted = row - row.max()
    return shifted - np.log(np.exp(shifted).sum())


def test_joint_log_prob_and_entropy_sum_over_uvs_and_components():
    rng = np.random.default_rng(1)
    n, uvs = 4, 3
    logits = rng.normal(size=(n, uvs, sum(DIMS)))
    actions = np.stack([rng.integers(0, d, size=(n, uvs)) for d in DIMS], axis=-1).reshape(n, uvs * 3)
    expected_logp = np.zeros(n)
    expected_entropy = np.zeros(n)
    for i in range(n):
        for u in range(uvs):
            start = 0
            for c, size in enumerate(DIMS):
                log_probs = reference_log_softmax(logits[i, u, start:start + size])
                expected_logp[i] += log_probs[actions[i, u * 3 + c]]
                expected_entropy[i] -= (np.exp(log_probs) * log_probs).sum()
                start += size
    got_logp = joint_log_prob(torch.tensor(logits), torch.tensor(actions), DIMS).numpy()
    np.testing.assert_allclose(got_logp, expected_logp, rtol=1e-10)
    np.testing.assert_allclose(joint_entropy(torch.tensor(logits), DIMS).numpy(), expected_entropy, rtol=1e-10)
    bonus = entropy_bonus(torch.tensor(logits).reshape(2, 2, uvs, -1), DIMS)
    assert float(bonus) == pytest.approx(expected_entropy.mean(), rel=1e-10)


def test_uniform_policy_entropy_is_the_log_of_the_joint_action_count():
    logits = torch.zeros(1, 2, sum(DIMS))
    assert float(joint_entropy(logits, DIMS)[0]) == pytest.approx(2 * math.log(math.prod(DIMS)), rel=1e-6)


def test_sampling_follows_the_policy_and_greedy_takes_the_mode():
    logits = torch.full((20000, 1, sum(DIMS)), -20.0)
    logits[:, 0, 1] = 0.0  # polar 1 or 3, equally likely
    logits[:, 0, 3] = 0.0
    logits[:, 0, 5 + 6] = 0.0  # azimuth 6
    logits[:, 0, 13 + 4] = 0.0  # distance 4
    actions, logp = sample_actions(logits, DIMS, np.random.default_rng(0))
    assert set(np.unique(actions[:, 0].numpy())) == {1, 3}
    assert abs((actions[:, 0] == 1).float().mean().item() - 0.5) < 0.02
    assert (actions[:, 1] == 6).all() and (actions[:, 2] == 4).all()
    np.testing.assert_allclose(logp.numpy(), math.log(0.5), atol=1e-4)
    again, _ = sample_actions(logits, DIMS, np.random.default_rng(0))
    assert torch.equal(actions, again)
    greedy, _ = sample_actions(logits[:2], DIMS, None, greedy=True)
    assert greedy.tolist() == [[1, 6, 4], [1, 6, 4]]
    torch_rng = torch.Generator().manual_seed(3)
    sampled, _ = sample_actions(logits[:100], DIMS, torch_rng)
    assert set(np.unique(sampled[:, 0].numpy())) <= {1, 3}
    # the log-prob returned with the draw is the joint one of those actions, for several UVs too
    mixed = torch.randn(64, 3, sum(DIMS))
    for greedy in (False, True):
        drawn, drawn_logp = sample_actions(mixed, DIMS, np.random.default_rng(1), greedy=greedy)
        torch.testing.assert_close(drawn_logp, joint_log_prob(mixed, drawn, DIMS))


def test_flat_move_index_is_the_env_move_table_row():
    scene = load_scene("tiny")
    core = SimCore(scene, scene.sim_params(), n_envs=1)
    rng = np.random.default_rng(2)
    params: SimParams = core.params
    dims = (params.n_polar, params.n_azimuth, params.n_distance)
    triples = np.stack([rng.integers(0, d, size=(6, 2)) for d in dims], axis=-1)
    expected = core.action_index(triples)
    got = flat_move_index(torch.tensor(triples.reshape(6, 6)), 2, dims).numpy()
    np.testing.assert_array_equal(got, expected)


def test_value_loss_is_eq13_mean_square():
    values = torch.tensor([1.0, 2.0, -1.0], requires_grad=True)
    targets = torch.tensor([0.0, 4.0, -1.0])
    loss = value_loss(values, targets)
    assert loss.item() == pytest.approx((1 + 4 + 0) / 3)
    loss.backward()
    np.testing.assert_allclose(values.grad.numpy(), [2 / 3, -4 / 3, 0.0], rtol=1e-6)


def test_pixel_control_rewards_on_a_hand_made_sequence():
    obs = torch.zeros(3, 1, 2, 2, 4, 4)  # T + 1 = 3 states, cells of (1, 2, 2) cubes -> grid (2, 2, 2)
    obs[1, 0, 0, 0, 0, 0] = 1.0  # step 0: one cube of channel 0 in cell (0, 0, 0) changes by 1
    obs[1, 0, 1, 1, 3, 3] = 0.5  # and one cube of channel 1 in cell (1, 1, 1) by 0.5
    obs[2] = obs[1]
    obs[2, 0, 1, 1, 3, 3] = 0.0  # step 1: that cube changes back
    rewards = pixel_control_rewards(obs, (1, 2, 2))
    assert rewards.shape == (2, 1, 2, 2, 2)
    cube_count = 2 * 1 * 2 * 2  # channels x cubes per cell
    expected0 = torch.zeros(2, 2, 2)
    expected0[0, 0, 0] = 1.0 / cube_count
    expected0[1, 1, 1] = 0.5 / cube_count
    expected1 = torch.zeros(2, 2, 2)
    expected1[1, 1, 1] = 0.5 / cube_count
    torch.testing.assert_close(rewards[0, 0], expected0)
    torch.testing.assert_close(rewards[1, 0], expected1)


def test_pixel_control_rewards_ignore_cubes_beyond_whole_cells():
    obs = torch.zeros(2, 1, 1, 1, 5, 5)
    obs[1, 0, 0, 0, 4, 4] = 1.0  # the fifth row and column do not fill a 2 x 2 cell
    rewards = pixel_control_rewards(obs, (1, 2, 2))
    assert rewards.shape == (1, 1, 1, 2, 2)
    assert float(rewards.abs().sum()) == 0.0


def test_pixel_control_loss_and_targets_follow_eq16():
    config = make_algo_config("drl-disastervc", pc_gamma=0.5, pc_n_step=2, unroll_length=3, batch_size=3)
    T, B, U = 3, 1, 2
    obs = torch.zeros(T + 1, B, 1, 1, 1, 1)
    obs[1] = 1.0  # changes 0 -> 1 -> 0 -> 0: intrinsic rewards 1, 1, 0
    bootstrap = torch.arange(T + 1, dtype=torch.float32).reshape(T + 1, 1, 1, 1, 1, 1).expand(T + 1, B, U, 1, 1, 1)
    dones = torch.tensor([[False], [True], [False]])
    q_taken = torch.zeros(T, B, U, 1, 1, 1, requires_grad=True)
    loss = pixel_control_term(config, obs, dones, q_taken, bootstrap, (1, 1, 1))
    # y_0 = r0 + 0.5 r1 (the end after step 1 cuts the bootstrap); r1 is zeroed across that end
    # y_1 = 0 (reward across the end zeroed, no bootstrap); y_2 = r2 + 0.5 * max Q(s_3) = 0 + 0.5 * 3
    targets = torch.tensor([1.0, 0.0, 1.5])
    expected = (targets ** 2).mean() * U
    assert loss.item() == pytest.approx(float(expected))
    direct = pixel_control_loss(q_taken.detach(), targets.reshape(T, 1, 1, 1, 1, 1).expand(T, B, U, 1, 1, 1))
    assert float(direct) == pytest.approx(float(expected))
    loss.backward()
    assert q_taken.grad is not None and float(q_taken.grad.abs().sum()) > 0


def test_total_loss_weights_the_terms():
    config = make_algo_config("drl-disastervc", value_loss_weight=0.25, entropy_weight=0.1, pc_loss_weight=2.0)
    terms = LossTerms(policy=torch.tensor(1.0), value=torch.tensor(4.0), entropy=torch.tensor(3.0),
                      pixel_control=torch.tensor(0.5))
    assert float(total_loss(terms, config)) == pytest.approx(1.0 + 1.0 - 0.3 + 1.0)


@pytest.mark.parametrize("surrogate", ["gae-vtrace-clip", "vtrace", "nstep"])
def test_normalized_advantages_make_the_policy_term_blind_to_the_reward_scale(surrogate):
    from disastervc.common.algos.objectives import policy_terms

    torch.manual_seed(0)
    T, B = 6, 4
    learner_logp, behaviour_logp, target_logp = (-torch.rand(T, B) for _ in range(3))
    rewards, discounts, values = torch.randn(T, B), torch.full((T, B), 0.9), torch.zeros(T + 1, B)

    def loss(scale: float, normalize: bool) -> float:
        config = make_algo_config("drl-disastervc", surrogate=surrogate, normalize_advantages=normalize)
        return float(policy_terms(config, learner_logp, behaviour_logp, target_logp, rewards * scale, discounts,
                                  values).policy_loss)

    assert loss(10.0, True) == pytest.approx(loss(1.0, True), rel=1e-5)
    assert loss(10.0, False) == pytest.approx(10 * loss(1.0, False), rel=1e-5)


def test_a_linear_lr_schedule_falls_to_five_percent_and_the_learner_applies_it():
    from disastervc.common.algos.learner import Learner

    constant = make_algo_config("drl-disastervc", lr=1e-3, lr_schedule="constant")
    linear = make_algo_config("drl-disastervc", lr=1e-3, lr_schedule="linear")
    assert [constant.lr_at(p) for p in (0.0, 0.5, 2.0)] == [1e-3] * 3
    assert [linear.lr_at(p) for p in (-1.0, 0.0, 0.5, 1.0, 3.0)] == pytest.approx([1e-3, 1e-3, 5.25e-4, 5e-5, 5e-5])
    learner = Learner(make_algo_config("drl-disastervc", lr=1e-3, lr_schedule="linear", ego_channels=(4, 4),
                                       fc_width=16, use_pc=False), (2, 5, 15, 15), 2, (5, 8, 5))
    learner.set_progress(0.5)
    assert [group["lr"] for group in learner.optimizer.param_groups] == pytest.approx([5.25e-4])
    with pytest.raises(ValueError, match="lr_schedule must be one of"):
        make_algo_config("drl-disastervc", lr_schedule="cosine")


def test_an_entropy_schedule_falls_linearly_and_the_learner_applies_it():
    from disastervc.common.algos.learner import Learner

    constant = make_algo_config("drl-disastervc", entropy_weight=0.03, entropy_final_weight=None)
    falling = make_algo_config("drl-disastervc", entropy_weight=0.03, entropy_final_weight=0.001)
    assert [constant.entropy_weight_at(p) for p in (0.0, 0.5, 2.0)] == [0.03] * 3
    assert [falling.entropy_weight_at(p) for p in (-1.0, 0.0, 0.5, 1.0, 3.0)] == pytest.approx(
        [0.03, 0.03, 0.0155, 0.001, 0.001])
    learner = Learner(make_algo_config("drl-disastervc", entropy_weight=0.03, entropy_final_weight=0.001,
                                       ego_channels=(4, 4), fc_width=16, use_pc=False), (2, 5, 15, 15), 2, (5, 8, 5))
    assert learner.entropy_weight == pytest.approx(0.03)
    learner.set_progress(0.5)
    assert learner.entropy_weight == pytest.approx(0.0155)
    terms = LossTerms(torch.tensor(0.0), torch.tensor(0.0), torch.tensor(2.0), torch.tensor(0.0))
    assert float(total_loss(terms, falling, learner.entropy_weight)) == pytest.approx(-0.031)
    assert float(total_loss(terms, falling)) == pytest.approx(-0.06)
    with pytest.raises(ValueError, match="entropy_final_weight must be a finite number >= 0"):
        make_algo_config("drl-disastervc", entropy_final_weight=-0.1)
