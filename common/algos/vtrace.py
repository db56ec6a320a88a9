"""Off-policy return and advantage estimators over time-major (T, B, ...) tensors.

Conventions shared by every function here: ``rewards[t]`` is the reward received after the action
at step t (the paper's r_{t+1} in eq 1); ``discounts[t]`` is gamma * (1 - done_t), so a zero stops
every sum and product at an episode end; ``values`` has T + 1 rows, the last one bootstrapping
the sequence. Sums that the paper runs to t + n - 1 stop at the end of the sequence (n = T - t).
All functions are pure and differentiable in none of their inputs: call them on detached tensors.
"""

from __future__ import annotations

from typing import NamedTuple

import torch


class VTraceReturns(NamedTuple):
    vs: torch.Tensor
    """(T, B) V-trace value targets v_s of eq 1."""
    pg_advantages: torch.Tensor
    """(T, B) rho_s (r_s + gamma_s v_{s+1} - V(x_s)): the policy-gradient weight of IMPALA."""


class GaeVTraceReturns(NamedTuple):
    advantages: torch.Tensor
    """(T, B) A_hat(n, t) of eq 11."""
    targets: torch.Tensor
    """(T, B) y_t = V(s_t) + A_hat(n, t) of eq 10."""


def _check(discounts: torch.Tensor, rewards: torch.Tensor, values: torch.Tensor) -> None:
    if rewards.shape != discounts.shape or values.shape[0] != rewards.shape[0] + 1 \
            or values.shape[1:] != rewards.shape[1:]:
        raise ValueError(f"expected rewards and discounts (T, B) and values (T + 1, B), got "
                         f"{tuple(rewards.shape)}, {tuple(discounts.shape)}, {tuple(values.shape)}")


@torch.no_grad()
def vtrace_targets(log_rhos: torch.Tensor, discounts: torch.Tensor, rewards: torch.Tensor,
                   values: torch.Tensor, rho_bar: float = 1.0, c_bar: float = 1.0) -> VTraceReturns:
    """IMPALA's V-trace targets, eq 1:
    v_s = V(x_s) + sum_{t=s}^{T-1} (prod_{i=s}^{t-1} gamma_i c_i) rho_t delta_t,
    delta_t = r_t + gamma_t V(x_{t+1}) - V(x_t), rho_t = min(rho_bar, pi/mu), c_i = min(c_bar, pi/mu).

    log_rhos: (T, B) log pi(a_t|x_t) - log mu(a_t|x_t) of the learner's vs the actor's policy.
    """
    _check(discounts, rewards, values)
    rhos = torch.exp(log_rhos)
    clipped_rhos = torch.clamp(rhos, max=rho_bar)
    cs = torch.clamp(rhos, max=c_bar)
    deltas = clipped_rhos * (rewards + discounts * values[1:] - values[:-1])
    vs_minus_v = torch.zeros_like(values)
    # backwards: v_s - V(x_s) = delta_s + gamma_s c_s (v_{s+1} - V(x_{s+1}))
    for t in range(rewards.shape[0] - 1, -1, -1):
        vs_minus_v[t] = deltas[t] + discounts[t] * cs[t] * vs_minus_v[t + 1]
    vs = values + vs_minus_v  # row T is V(x_T): the bootstrap
    pg_advantages = clipped_rhos * (rewards + discounts * vs[1:] - values[:-1])
    return VTraceReturns(vs=vs[:-1], pg_advantages=pg_advantages)


@torch.no_grad()
def gae_vtrace_advantages(log_target_over_behaviour: torch.Tensor, discounts: torch.Tensor,
                          rewards: torch.Tensor, values: torch.Tensor, lam: float,
                          c_bar: float = 1.0) -> GaeVTraceReturns:
    """GAE-lambda with V-trace traces, eqs 10 and 11:
    A_hat(n, t) = sum_{i=t}^{T-1} (lambda gamma)^{i-t} (prod_{j=t}^{i-1} c_j) delta_i V,
    c_j = min(c_bar, pi_tar(a_j|s_j) / pi_act(a_j|s_j)), delta_i V = r_i + gamma V(s_{i+1}) - V(s_i),
    y_t = V(s_t) + A_hat(n, t). gamma here is the per-step ``discounts`` (0 after an episode end).

    log_target_over_behaviour: (T, B) log pi_tar(a_t|s_t) - log pi_act(a_t|s_t).
    On-policy (pi_tar = pi_act) with c_bar >= 1 this is plain GAE-lambda.
    """
    _check(discounts, rewards, values)
    cs = torch.clamp(torch.exp(log_target_over_behaviour), max=c_bar)
    deltas = rewards + discounts * values[1:] - values[:-1]
    advantages = torch.zeros_like(values)
    for t in range(rewards.shape[0] - 1, -1, -1):  # A_t = delta_t + lambda gamma_t c_t A_{t+1}
        advantages[t] = deltas[t] + lam * discounts[t] * cs[t] * advantages[t + 1]
    return GaeVTraceReturns(advantages=advantages[:-1], targets=values[:-1] + advantages[:-1])


@torch.no_grad()
def nstep_returns(rewards: torch.Tensor, discounts: torch.Tensor, bootstrap: torch.Tensor,
                  n_step: int) -> torch.Tensor:
    """n-step bootstrapped returns, shortened at the end of the sequence:
    y_t = sum_{k=0}^{m-1} (prod_{j<k} gamma_{t+j}) r_{t+k} + (prod_{j<m} gamma_{t+j}) bootstrap_{t+m},
    m = min(n, T - t). Used for A2C's returns (n = T) and eq 16's pixel-control targets.

    rewards: (T, B, ...); discounts: (T, B) or the shape of rewards; bootstrap: (T + 1, B, ...), e.g.
    V(s) or max_a Q(s, a). Trailing dims of rewards and bootstrap must match.
    """
    if n_step < 1:
        raise ValueError(f"n_step must be >= 1, got {n_step}")
    T = rewards.shape[0]
    if bootstrap.shape[0] != T + 1 or bootstrap.shape[1:] != rewards.shape[1:]:
        raise ValueError(f"bootstrap must have shape (T + 1, ...) = {(T + 1, *rewards.shape[1:])}, "
                         f"got {tuple(bootstrap.shape)}")
    discounts = discounts.reshape(*discounts.shape, *([1] * (rewards.dim() - discounts.dim())))
    discounts = discounts.expand_as(rewards)
    returns = torch.zeros_like(rewards)
    accumulated = torch.ones_like(rewards)
    steps = min(n_step, T)
    for k in range(steps):
        # row t sees r_{t+k}; past the end the reward is 0 and the discount 1, so sums stop at T
        shifted_rewards = torch.cat([rewards[k:], torch.zeros_like(rewards[:k])])
        shifted_discounts = torch.cat([discounts[k:], torch.ones_like(discounts[:k])])
        returns = returns + accumulated * shifted_rewards
        accumulated = accumulated * shifted_discounts
    boot_index = torch.clamp(torch.arange(T, device=rewards.device) + steps, max=T)
    return returns + accumulated * bootstrap[boot_index]
