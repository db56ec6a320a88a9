"""V-trace (eq 1), GAE-V-trace (eqs 10-11) and n-step returns against slow NumPy references
written straight from the equations, with explicit loops."""

import numpy as np
import pytest
import torch

from disastervc.common.algos.vtrace import gae_vtrace_advantages, nstep_returns, vtrace_targets

T, B = 7, 4


def random_case(seed: int, done_rate: float = 0.25):
    rng = np.random.default_rng(seed)
    rewards = rng.normal(size=(T, B))
    values = rng.normal(size=(T + 1, B))
    dones = rng.random((T, B)) < done_rate
    dones[3, 0] = True  # an episode end in the middle of sequence 0, for sure
    discounts = 0.9 * (~dones)
    log_ratio = rng.normal(scale=0.8, size=(T, B))  # clearly off-policy: ratios from 0.1 to 10
    return rewards, values, discounts, log_ratio


def reference_vtrace(log_rhos, discounts, rewards, values, rho_bar, c_bar):
    """Eq 1 literally: v_s = V(x_s) + sum_t (prod_{i<t} gamma_i c_i) rho_t delta_t."""
    rhos = np.exp(log_rhos)
    vs = np.zeros((T, B))
    pg = np.zeros((T, B))
    for b in range(B):
        for s in range(T):
            total = values[s, b]
            for t in range(s, T):
                product = 1.0
                for i in range(s, t):
                    product *= discounts[i, b] * min(c_bar, rhos[i, b])
                delta = rewards[t, b] + discounts[t, b] * values[t + 1, b] - values[t, b]
                total += product * min(rho_bar, rhos[t, b]) * delta
            vs[s, b] = total
    for b in range(B):
        for s in range(T):
            next_vs = vs[s + 1, b] if s + 1 < T else values[T, b]
            pg[s, b] = min(rho_bar, rhos[s, b]) * (rewards[s, b] + discounts[s, b] * next_vs - values[s, b])
    return vs, pg


def reference_gae_vtrace(log_c, discounts, rewards, values, lam, c_bar):
    """Eq 11 literally: A_t = sum_i (lambda gamma)^(i-t) (prod_{j<i} c_j) delta_i, gamma per step."""
    cs = np.minimum(c_bar, np.exp(log_c))
    advantages = np.zeros((T, B))
    for b in range(B):
        for t in range(T):
            total = 0.0
            for i in range(t, T):
                weight = 1.0
                for j in range(t, i):
                    weight *= lam * discounts[j, b] * cs[j, b]
                delta = rewards[i, b] + discounts[i, b] * values[i + 1, b] - values[i, b]
                total += weight * delta
            advantages[t, b] = total
    return advantages, values[:T] + advantages


def reference_gae(discounts, rewards, values, lam):
    """Plain GAE-lambda (Schulman et al.) by its backward recursion."""
    advantages = np.zeros((T + 1, B))
    for t in reversed(range(T)):
        delta = rewards[t] + discounts[t] * values[t + 1] - values[t]
        advantages[t] = delta + lam * discounts[t] * advantages[t + 1]
    return advantages[:T]


def reference_nstep(rewards, discounts, bootstrap, n):
    out = np.zeros_like(rewards)
    for b in range(rewards.shape[1]):
        for t in range(T):
            total, product = 0.0, 1.0
            m = min(n, T - t)
            for k in range(m):
                total += product * rewards[t + k, b]
                product *= discounts[t + k, b]
            out[t, b] = total + product * bootstrap[t + m, b]
    return out


def tt(array):
    return torch.tensor(array, dtype=torch.float64)


@pytest.mark.parametrize(("seed", "rho_bar", "c_bar"), [(0, 1.0, 1.0), (1, 2.0, 1.0), (2, 0.5, 0.8), (3, 5.0, 3.0)])
def test_vtrace_matches_eq1_reference_off_policy(seed, rho_bar, c_bar):
    rewards, values, discounts, log_rhos = random_case(seed)
    got = vtrace_targets(tt(log_rhos), tt(discounts), tt(rewards), tt(values), rho_bar=rho_bar, c_bar=c_bar)
    vs, pg = reference_vtrace(log_rhos, discounts, rewards, values, rho_bar, c_bar)
    np.testing.assert_allclose(got.vs.numpy(), vs, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(got.pg_advantages.numpy(), pg, rtol=1e-10, atol=1e-10)


def test_vtrace_on_policy_equals_nstep_returns():
    rewards, values, discounts, _ = random_case(4)
    on_policy = np.zeros((T, B))
    got = vtrace_targets(tt(on_policy), tt(discounts), tt(rewards), tt(values), rho_bar=1.5, c_bar=1.0)
    expected = reference_nstep(rewards, discounts, values, n=T)
    np.testing.assert_allclose(got.vs.numpy(), expected, rtol=1e-10, atol=1e-10)


def test_vtrace_does_not_bootstrap_across_an_episode_end():
    rewards, values, discounts, log_rhos = random_case(5)
    got = vtrace_targets(tt(log_rhos), tt(discounts), tt(rewards), tt(values), rho_bar=2.0, c_bar=1.0)
    changed_values = values.copy()
    changed_values[4:, 0] += 100.0  # after the end at t = 3 in sequence 0
    changed = vtrace_targets(tt(log_rhos), tt(discounts), tt(rewards), tt(changed_values), rho_bar=2.0, c_bar=1.0)
    np.testing.assert_allclose(changed.vs.numpy()[:4, 0], got.vs.numpy()[:4, 0], atol=1e-10)
    assert not np.allclose(changed.vs.numpy()[4:, 0], got.vs.numpy()[4:, 0])


@pytest.mark.parametrize(("seed", "lam", "c_bar"), [(0, 0.995, 1.0), (1, 0.9, 1.0), (2, 0.5, 0.7), (3, 1.0, 2.0)])
def test_gae_vtrace_matches_eq11_reference_off_policy(seed, lam, c_bar):
    rewards, values, discounts, log_c = random_case(seed)
    got = gae_vtrace_advantages(tt(log_c), tt(discounts), tt(rewards), tt(values), lam=lam, c_bar=c_bar)
    advantages, targets = reference_gae_vtrace(log_c, discounts, rewards, values, lam, c_bar)
    np.testing.assert_allclose(got.advantages.numpy(), advantages, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(got.targets.numpy(), targets, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("c_bar", [1.0, 3.0])
def test_gae_vtrace_on_policy_is_plain_gae(c_bar):
    rewards, values, discounts, _ = random_case(6)
    got = gae_vtrace_advantages(tt(np.zeros((T, B))), tt(discounts), tt(rewards), tt(values), lam=0.95,
                                c_bar=c_bar)
    np.testing.assert_allclose(got.advantages.numpy(), reference_gae(discounts, rewards, values, 0.95),
                               rtol=1e-10, atol=1e-10)


def test_gae_vtrace_truncates_traces_when_target_is_far_from_behaviour():
    rewards, values, discounts, _ = random_case(7, done_rate=0.0)
    tiny_c = np.full((T, B), -50.0)  # pi_tar / pi_act ~ 0: every trace cut, A_t = delta_t
    got = gae_vtrace_advantages(tt(tiny_c), tt(discounts), tt(rewards), tt(values), lam=0.995, c_bar=1.0)
    deltas = rewards + discounts * values[1:] - values[:-1]
    np.testing.assert_allclose(got.advantages.numpy(), deltas, atol=1e-10)


@pytest.mark.parametrize("n", [1, 3, T, T + 5])
def test_nstep_returns_match_reference(n):
    rewards, values, discounts, _ = random_case(8)
    got = nstep_returns(tt(rewards), tt(discounts), tt(values), n_step=n)
    np.testing.assert_allclose(got.numpy(), reference_nstep(rewards, discounts, values, n), rtol=1e-10,
                               atol=1e-10)


def test_nstep_returns_broadcast_discounts_over_trailing_dims():
    rng = np.random.default_rng(9)
    rewards = rng.normal(size=(T, B, 3, 2))
    bootstrap = rng.normal(size=(T + 1, B, 3, 2))
    _, _, discounts, _ = random_case(9)
    got = nstep_returns(tt(rewards), tt(discounts), tt(bootstrap), n_step=4).numpy()
    for i in range(3):
        for j in range(2):
            np.testing.assert_allclose(got[:, :, i, j], reference_nstep(rewards[:, :, i, j], discounts,
                                                                        bootstrap[:, :, i, j], 4), atol=1e-10)


def test_shape_errors_are_reported():
    with pytest.raises(ValueError, match="values"):
        vtrace_targets(torch.zeros(T, B), torch.zeros(T, B), torch.zeros(T, B), torch.zeros(T, B))
    with pytest.raises(ValueError, match="n_step"):
        nstep_returns(torch.zeros(T, B), torch.zeros(T, B), torch.zeros(T + 1, B), n_step=0)
