"""Adaptive reward scaling: divide rewards by a running RMS of the discounted returns they make.

Why: the scale of eq 9's reward changes by orders of magnitude with the scene and with the policy.
On the tiny scene a uniform random policy earns about -0.8 a slot (refused moves cost ``penalty`` = 1
each), while a policy that refuses nothing earns 0.001 to 0.1 a slot from collection (d/e times
(1 - drop share) times kappa_t, and the drop share is near 0.9 while most PoIs still hold data). One
fixed ``reward_scale`` cannot suit both: returns of -50 make the value head drag the shared trunk's
activations (and so the policy logits) up until the policy is deterministic after ~80 updates, and
returns of 0.5 leave the advantages too small for the policy to move within minutes. Dividing by
the running RMS of the returns keeps value targets and advantages of order 1 in both regimes, and as
the policy stops being penalised the scale falls and the collection rewards come through.

The statistic is computed where the learner can compute it: on each batch it sees, the discounted
return of the rest of each sequence, G_t = r_t + gamma_t G_{t+1} with G_T = 0 (no bootstrap, so it
does not depend on the value head it will train; ``discounts`` already cut episode ends). The RMS
rather than the standard deviation is used, so that a policy that is penalised every slot (constant
return, zero spread) is not amplified without bound. Like PPO's reward scaling (Engstrom et al.
2020, "Implementation Matters in Deep Policy Gradients"), it rescales but does not shift rewards,
so the ordering of returns, and the optimal policy, are unchanged.
"""

from __future__ import annotations

import math

import torch


@torch.no_grad()
def partial_discounted_returns(rewards: torch.Tensor, discounts: torch.Tensor) -> torch.Tensor:
    """G_t = r_t + discounts_t G_{t+1}, G_T = 0, over time-major (T, B) tensors (vtrace's conventions)."""
    if rewards.shape != discounts.shape or rewards.dim() < 1:
        raise ValueError(f"rewards and discounts must have the same (T, B) shape, got {tuple(rewards.shape)}, "
                         f"{tuple(discounts.shape)}")
    returns = torch.zeros_like(rewards)
    following = torch.zeros_like(rewards[0])
    for t in range(rewards.shape[0] - 1, -1, -1):
        following = rewards[t] + discounts[t] * following
        returns[t] = following
    return returns


class ReturnScale:
    """Bias-corrected exponential moving average of mean(G^2) over batches; ``scale`` is its square
    root, at least ``floor`` (so that an all-zero reward stream is not divided by ~0)."""

    def __init__(self, decay: float, floor: float) -> None:
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"decay must be in [0, 1), got {decay}")
        if not (floor > 0 and math.isfinite(floor)):
            raise ValueError(f"floor must be a finite number > 0, got {floor}")
        self.decay = decay
        self.floor = floor
        self.mean_square = 0.0
        """The EMA before bias correction (starts at 0)."""
        self.batches = 0

    def update(self, rewards: torch.Tensor, discounts: torch.Tensor) -> None:
        """Fold one batch's partial returns into the average."""
        batch_mean_square = float(partial_discounted_returns(rewards, discounts).pow(2).mean())
        if not math.isfinite(batch_mean_square):  # folded in, it would divide every later reward to 0
            return
        self.mean_square = self.decay * self.mean_square + (1.0 - self.decay) * batch_mean_square
        self.batches += 1

    @property
    def scale(self) -> float:
        """sqrt(EMA / (1 - decay^batches)), at least ``floor``; ``floor`` before any update."""
        if self.batches == 0:
            return self.floor
        corrected = self.mean_square / (1.0 - self.decay ** self.batches)
        return max(math.sqrt(corrected), self.floor)

    def state_dict(self) -> dict[str, float | int]:
        return {"mean_square": self.mean_square, "batches": self.batches}

    def load_state_dict(self, state: dict[str, float | int]) -> None:
        """A non-finite saved average (written before updates skipped them) starts afresh."""
        mean_square = float(state["mean_square"])
        finite = math.isfinite(mean_square) and mean_square >= 0
        self.mean_square = mean_square if finite else 0.0
        self.batches = int(state["batches"]) if finite else 0
