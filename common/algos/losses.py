"""The loss terms of section 4.1.2 and 4.2.2 as pure functions of tensors (each returns a scalar
to minimise unless it says otherwise), and their weighted total (Algorithm 2, line 8)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch.nn import functional as F  # noqa: N812 (the torch convention)

from disastervc.common.algos.config import AlgoConfig
from disastervc.common.algos.distributions import joint_entropy


def target_clipped_log_ratio(learner_logp: torch.Tensor, behaviour_logp: torch.Tensor,
                             target_logp: torch.Tensor, rho: float) -> torch.Tensor:
    """log of eq 12's ratio min(pi_act / pi_tar, rho) * pi_theta / pi_act (differentiable in
    ``learner_logp`` only; the other two are data)."""
    truncated = torch.clamp(behaviour_logp - target_logp, max=math.log(rho)).detach()
    return truncated + learner_logp - behaviour_logp.detach()


def clipped_target_surrogate(learner_logp: torch.Tensor, behaviour_logp: torch.Tensor,
                             target_logp: torch.Tensor, advantages: torch.Tensor, rho: float,
                             epsilon: float) -> torch.Tensor:
    """Negative of eq 12: -mean min(ratio * A, clip(ratio, 1 - eps, 1 + eps) * A) with
    ratio = min(pi_act / pi_tar, rho) * pi_theta / pi_act. Inputs are joint log-probs (T, B) and the
    eq 11 advantages (detached). Outside the trust region, in the direction A pushes, the gradient
    is zero (the clipped term is the min)."""
    ratio = torch.exp(target_clipped_log_ratio(learner_logp, behaviour_logp, target_logp, rho))
    advantages = advantages.detach()
    unclipped = ratio * advantages
    clipped = torch.clamp(ratio, 1.0 - epsilon, 1.0 + epsilon) * advantages
    return -torch.minimum(unclipped, clipped).mean()


def policy_gradient_loss(learner_logp: torch.Tensor, advantages: torch.Tensor) -> torch.Tensor:
    """-mean log pi_theta(a_t|s_t) * A_t: IMPALA's loss when A_t is V-trace's rho-clipped
    ``pg_advantages`` (eq 1) and A2C's when it is the n-step return minus V."""
    return -(learner_logp * advantages.detach()).mean()


def value_loss(values: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Eq 13: mean (y_t - V_phi(s_t))^2 with the targets detached."""
    return (targets.detach() - values).pow(2).mean()


def entropy_bonus(logits: torch.Tensor, action_dims: Sequence[int]) -> torch.Tensor:
    """Eq 14 averaged over states: the joint multi-agent entropy, summed over UVs and components
    (the joint policy factorises). Logits (..., U, sum dims). A bonus: the total loss subtracts it."""
    flat = logits.reshape(-1, *logits.shape[-2:])
    return joint_entropy(flat, action_dims).mean()


def pixel_control_rewards(obs_seq: torch.Tensor, cell_shape: Sequence[int]) -> torch.Tensor:
    """Section 4.2.2's intrinsic reward r_t^aux: the mean absolute change of the observation between
    s_t and s_{t+1}, over the channels and the cubes of each pixel-control cell.

    obs_seq: (T + 1, B, C, Z, X, Y); cell_shape: (cz, cx, cy) cubes per cell. Returns (T, B, Z // cz,
    X // cx, Y // cy); cubes left over at the far edges are ignored, like the first convolution does.
    """
    if obs_seq.dim() != 6 or len(cell_shape) != 3:
        raise ValueError(f"expected obs (T + 1, B, C, Z, X, Y) and a 3D cell, got {tuple(obs_seq.shape)}, "
                         f"{tuple(cell_shape)}")
    T, B, C = obs_seq.shape[0] - 1, obs_seq.shape[1], obs_seq.shape[2]
    change = torch.sub(obs_seq[1:], obs_seq[:-1]).abs_()  # in place: observations are large (60 MB a batch)
    pooled = F.avg_pool3d(change.reshape(T * B, C, *change.shape[3:]), kernel_size=tuple(cell_shape))
    return pooled.mean(dim=1).reshape(T, B, *pooled.shape[2:])


def pixel_control_loss(q_taken: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Eq 16: E (y_t^aux - Q^aux(s_t, a_t))^2 per cell, summed over UVs (one Q head per UV).

    q_taken: (T, B, U, z, x, y) the online Q of each UV's taken move; targets: same shape, detached.
    """
    per_uv = (targets.detach() - q_taken).pow(2).flatten(start_dim=3).mean(-1)  # (T, B, U)
    return per_uv.sum(-1).mean()


class LossTerms(NamedTuple):
    policy: torch.Tensor
    value: torch.Tensor
    entropy: torch.Tensor
    pixel_control: torch.Tensor


def total_loss(terms: LossTerms, config: AlgoConfig, entropy_weight: float | None = None) -> torch.Tensor:
    """Algorithm 2 line 8: L_policy + w_v L_value - w_e L_entropy + w_pc L_pixel; w_e is
    ``config.entropy_weight`` unless ``entropy_weight`` (the schedule's value now) is given."""
    w_e = config.entropy_weight if entropy_weight is None else entropy_weight
    return (terms.policy + config.value_loss_weight * terms.value - w_e * terms.entropy
            + config.pc_loss_weight * terms.pixel_control)
