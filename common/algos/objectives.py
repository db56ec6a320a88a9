"""How each surrogate turns one unrolled batch into its policy loss and value targets, and the
pixel-control term; the learner calls these with tensors it computed from the model."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch

from disastervc.common.algos import losses, vtrace
from disastervc.common.algos.config import AlgoConfig


class PolicyTerms(NamedTuple):
    policy_loss: torch.Tensor
    value_targets: torch.Tensor
    """(T, B) detached."""
    mean_ratio: float
    """Mean importance ratio the policy term used (eq 12's ratio, or pi_theta / pi_act)."""
    clip_fraction: float
    """Fraction of steps whose ratio was clipped (outside [1 - eps, 1 + eps], or above rho_bar)."""


def policy_terms(config: AlgoConfig, learner_logp: torch.Tensor, behaviour_logp: torch.Tensor,
                 target_logp: torch.Tensor, rewards: torch.Tensor, discounts: torch.Tensor,
                 values: torch.Tensor) -> PolicyTerms:
    """Policy loss and value targets of ``config.surrogate``. Log-probs are joint, (T, B); values are
    the online V, (T + 1, B), detached here; ``target_logp`` is pi_tar's (used by eqs 11-12 only)."""
    values = values.detach()
    if config.surrogate == "gae-vtrace-clip":
        gae = vtrace.gae_vtrace_advantages(target_logp - behaviour_logp, discounts, rewards, values,
                                           lam=config.lam, c_bar=config.c_bar)
        advantages = normalized(gae.advantages) if config.normalize_advantages else gae.advantages
        loss = losses.clipped_target_surrogate(learner_logp, behaviour_logp, target_logp, advantages,
                                               rho=config.rho_bar, epsilon=config.epsilon)
        with torch.no_grad():
            ratio = torch.exp(losses.target_clipped_log_ratio(learner_logp, behaviour_logp, target_logp,
                                                              config.rho_bar))
            clipped = (ratio < 1 - config.epsilon) | (ratio > 1 + config.epsilon)
        return PolicyTerms(loss, gae.targets, float(ratio.mean()), float(clipped.float().mean()))
    log_rhos = learner_logp.detach() - behaviour_logp
    ratio = torch.exp(log_rhos)
    if config.surrogate == "vtrace":
        returns = vtrace.vtrace_targets(log_rhos, discounts, rewards, values, rho_bar=config.rho_bar,
                                        c_bar=config.c_bar)
        pg_advantages = normalized(returns.pg_advantages) if config.normalize_advantages else returns.pg_advantages
        loss = losses.policy_gradient_loss(learner_logp, pg_advantages)
        clip_fraction = float((ratio > config.rho_bar).float().mean())
        return PolicyTerms(loss, returns.vs, float(ratio.mean()), clip_fraction)
    nstep = vtrace.nstep_returns(rewards, discounts, values, n_step=rewards.shape[0])
    advantages = nstep - values[:-1]
    loss = losses.policy_gradient_loss(learner_logp, normalized(advantages) if config.normalize_advantages
                                       else advantages)
    return PolicyTerms(loss, nstep, float(ratio.mean()), 0.0)


def normalized(advantages: torch.Tensor) -> torch.Tensor:
    """(A - mean A) / (std A + 1e-8) over the whole batch, detached (``normalize_advantages``)."""
    advantages = advantages.detach()
    return (advantages - advantages.mean()) / (advantages.std(unbiased=False) + 1e-8)


def pixel_control_term(config: AlgoConfig, obs: torch.Tensor, dones: torch.Tensor, q_taken: torch.Tensor,
                       bootstrap_max_q: torch.Tensor, cell_shape: Sequence[int]) -> torch.Tensor:
    """Eq 16's n-step Q-learning loss, per UV and summed over UVs.

    obs (T + 1, B, C, Z, X, Y); dones (T, B) bool; q_taken (T, B, U, z, x, y) the online Q of each
    UV's taken move; bootstrap_max_q (T + 1, B, U, z, x, y) max over moves of the target network's Q
    (or the online one's, detached). The intrinsic reward across an episode end compares two
    episodes, so it is zeroed there, and the bootstrap is cut like the task return's.
    """
    T, B, U = q_taken.shape[:3]
    not_done = (~dones).to(obs.dtype)
    intrinsic = losses.pixel_control_rewards(obs, cell_shape) * not_done.reshape(T, B, 1, 1, 1)
    intrinsic = intrinsic.unsqueeze(2).expand(T, B, U, *intrinsic.shape[2:])
    targets = vtrace.nstep_returns(intrinsic, config.pc_gamma * not_done, bootstrap_max_q.detach(),
                                   n_step=config.pc_n_step)
    return losses.pixel_control_loss(q_taken, targets)
