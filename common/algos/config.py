"""Hyperparameters of the learning algorithms: one frozen dataclass and the four named presets.

The paper's defaults (section 6.2): lr 7e-4, gamma 0.99, batch size 150, sequence length 15,
rho = 2, lambda = 0.995, epsilon = 0.3, b_M = 8, and H = 4 heads with b_K = 3 (Table 2's best).
Everything the paper leaves open (loss weights, t_tar, t_sync, pixel-control settings, channel
widths) is ours and says so in its docstring.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from disastervc.common.config.loader import build_dataclass

ALGO_NAMES = ("drl-disastervc", "impala", "impact", "ca2c")
SURROGATES = ("gae-vtrace-clip", "vtrace", "nstep")
ARCHITECTURES = ("ego", "paper")
LR_SCHEDULES = ("constant", "linear")
LINEAR_LR_FINAL_FRACTION = 0.05
"""Where ``lr_schedule = "linear"`` ends, as a fraction of ``lr``."""
OPTIMIZERS = ("adam", "rmsprop")


@dataclass(frozen=True)
class AlgoConfig:
    """Everything the learner and the acting model need to know; build with :func:`make_algo_config`."""

    name: str = "drl-disastervc"
    """Which preset this config came from (one of ``ALGO_NAMES``); checkpoints are checked against it."""
    lr: float = 7e-4
    """Learning rate of the optimizer (section 6.2)."""
    lr_schedule: str = "linear"
    """Beyond the paper, on by default: ``"linear"``: lr falls linearly with the run's progress (env steps
    learned from / the budget) to 5% of ``lr`` at the end, as PPO implementations do, so late updates
    cannot undo what the policy learned; ``"constant"`` is the paper's single lr. See
    docs/results/learning.md for what the learning defaults gave."""
    optimizer: str = "adam"
    """``"adam"`` or ``"rmsprop"`` (IMPALA's choice). Ours: Adam is less sensitive to its epsilon."""
    gamma: float = 0.99
    """Discount factor of the task reward (section 6.2)."""
    batch_size: int = 150
    """Transitions per learner batch (section 6.2's "batch size 150"). We read it as transitions, not
    sequences: 150 sequences of 16 observations of 200 kB each would be 480 MB a batch. A batch holds
    ``batch_size // unroll_length`` sequences (10 with the defaults); see :attr:`sequences_per_batch`."""
    unroll_length: int = 15
    """Steps per sequence, the n of eqs 1 and 11 (section 6.2's "sequence length 15")."""
    rho_bar: float = 2.0
    """Clip of the importance ratio: rho_bar of eq 1 (V-trace) and rho of eq 12 (section 6.2: 2)."""
    c_bar: float = 1.0
    """Clip c_bar of the trace coefficients c_i of eqs 1 and 11."""
    lam: float = 0.995
    """GAE lambda of eq 11 (section 6.2)."""
    epsilon: float = 0.3
    """Trust-region half width of eq 12's clip (section 6.2)."""
    b_M: int = 8  # noqa: N815 (the paper's name)
    """RER capacity in batches (section 4.1.1, 6.2)."""
    b_K: int = 3  # noqa: N815 (the paper's name)
    """Times each batch is replayed before it is discarded (Table 2's best: 3)."""
    heads: int = 4
    """Attention heads H of each MHRA module (Table 2's best: 4)."""
    attention_head_dim: int = 8
    """Width of q, k and v per head (g of eq 15). Ours; fixed per head, so more heads means more
    parameters, as the paper observes in section 6.2."""
    use_mhra: bool = True
    """MHRA modules after both 3D convolutions; False gives the plain 3D CNN of the ablation."""
    use_pc: bool = True
    """Auxiliary pixel-control head and loss (eq 16)."""
    use_target: bool = True
    """Clipped target network pi_tar of section 4.1.2 (eqs 11, 12); without it pi_tar is the current
    policy, detached."""
    use_rer: bool = True
    """Replay each batch up to ``b_K`` times from a ``b_M``-batch RER; False means each batch once."""
    surrogate: str = "gae-vtrace-clip"
    """Policy/value objective: ``"gae-vtrace-clip"`` (eqs 10-12), ``"vtrace"`` (IMPALA, eq 1, policy
    gradient with rho-clipped weights) or ``"nstep"`` (A2C: on-policy n-step returns, no weights)."""
    normalize_advantages: bool = True
    """Beyond the paper, on by default: divide the policy term's advantages by their standard deviation
    over the batch (after subtracting their mean), as PPO implementations do, so the policy's step size
    does not follow the scale of the returns. False gives the paper's eq 12 on eq 11's advantages."""
    shaping_weight: float = 0.0
    """Beyond the paper: potential-based shaping (Ng et al. 1999), F = gamma Phi(s') - Phi(s) added by the
    actor to every reward it sends, with Phi(s) = -shaping_weight * (mean over UVs of the distance to the
    nearest PoI still holding data) / l_max_m and Phi = 0 at a termination: it leads UVs towards data
    without changing which policy is optimal. 0 (default) turns it off; eq 9 stays the env's reward."""
    value_loss_weight: float = 0.5
    """Weight of eq 13 in the total loss. Ours (IMPALA's 0.5)."""
    entropy_weight: float = 0.015
    """Weight of the entropy bonus of eq 14 (subtracted) at the start of the run. Ours (IMPALA's range)."""
    entropy_final_weight: float | None = 0.0
    """Beyond the paper, on by default: the entropy weight falls linearly with the run's progress (as
    ``lr_schedule``'s) from ``entropy_weight`` at the start to this at the end: explore widely early, let
    the policy settle late (a constant 0.01 made the policy deterministic by 133k steps on small-city and
    it stopped improving at zeta 0.55). None keeps ``entropy_weight`` for the whole run."""
    pc_loss_weight: float = 0.05
    """Weight of the pixel-control loss of eq 16. Ours (UNREAL used 0.01 to 0.1)."""
    pc_gamma: float = 0.9
    """Discount of the intrinsic pixel-control reward. Ours (UNREAL's 0.9)."""
    pc_n_step: int = 15
    """n of eq 16's n-step Q-learning target; shortened at the end of a sequence."""
    t_tar: int = 10
    """Sync the target network (policy, value and PC together) every t_tar updates. Ours."""
    t_sync: int = 2
    """Publish weights to the actors every t_sync updates. Ours."""
    max_grad_norm: float = 40.0
    """Clip of the global gradient norm (IMPALA's 40); ``math.inf`` disables it."""
    reward_scale: float = 1.0
    """The learner multiplies env rewards by this (the env itself never scales), before any
    ``reward_normalization``."""
    reward_normalization: bool = True
    """Divide the (scaled) rewards by a running RMS of their discounted returns
    (:mod:`~disastervc.common.algos.normalization`). Ours, on by default since the tiny-scene learning
    test: eq 9's reward spans -1 a slot (refused moves) to 0.001 a slot (collection), and with the raw
    reward the value head's -50 returns made every algorithm's policy deterministic (pushing into a
    wall) within ~80 updates. It rescales, never shifts, so the optimal policy is unchanged."""
    return_scale_decay: float = 0.99
    """Per-batch decay of that running mean square (about the last 100 batches count). Ours."""
    return_scale_floor: float = 0.01
    """Smallest divisor of ``reward_normalization``, in reward units: a policy that earns nothing is not
    amplified without bound. Ours: below the ~0.02 per-sequence return of hovering over one PoI."""
    conv_channels: tuple[int, int] = (32, 64)
    """Output channels of the two 3D convolutions (section 4.2.1). Ours, sized for speed."""
    attention_grid: tuple[int, int, int] = (5, 5, 5)
    """Coarse (z, x, y) grid the first convolution maps onto (its kernel = stride = ceil(obs dim /
    grid dim)); the first MHRA attends over its cubes and pixel control scores its cells. Ours:
    attention is quadratic in cubes, 125 keeps it cheap."""
    fc_width: int = 256
    """Width of the two fully connected layers (section 4.2.1). Ours."""
    pc_channels: int = 32
    """Channels of the deconvolutional pixel-control head. Ours."""
    architecture: str = "ego"
    """``"ego"``: beyond the paper, every UV's policy reads a crop of the grid centred on itself and a
    global view centred on it, through encoders the UVs share, and scores every move of the move table
    (:mod:`~disastervc.common.models.ego`); MHRA and pixel control sit on top of it. ``"paper"``: section
    4.2's 3D CNN over the whole grid with the factorised (polar, azimuth, distance) policy
    (:mod:`~disastervc.common.models.network`). Reports say which one produced each number."""
    ego_radius_cubes: int = 5
    """``ego`` only: the local crop reaches this many cubes (20 m each) to every side of the UV; 5 is one
    longest move (100 m)."""
    ego_pool_cubes: int = 5
    """``ego`` only: the global view's squares are this many cubes wide (5 = 100 m)."""
    ego_channels: tuple[int, int] = (16, 32)
    """``ego`` only: channels of the global view's and of the local crop's two convolutions. Ours, sized
    so that a transition's forward and backward pass costs about a millisecond on one CPU core."""

    def __post_init__(self) -> None:
        if self.name not in ALGO_NAMES:
            raise ValueError(f"name must be one of {ALGO_NAMES}, got {self.name!r}")
        if self.surrogate not in SURROGATES:
            raise ValueError(f"surrogate must be one of {SURROGATES}, got {self.surrogate!r}")
        if self.architecture not in ARCHITECTURES:
            raise ValueError(f"architecture must be one of {ARCHITECTURES}, got {self.architecture!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        self._check_ranges()
        self._check_shapes()
        if not self.use_rer and (self.b_K != 1 or self.b_M != 1):
            raise ValueError(f"use_rer=False replays nothing, so b_M and b_K must be 1 (got b_M={self.b_M}, "
                             f"b_K={self.b_K}); set use_rer=True to replay batches")

    def _check_ranges(self) -> None:
        positive = {"lr": self.lr, "rho_bar": self.rho_bar, "c_bar": self.c_bar, "epsilon": self.epsilon,
                    "max_grad_norm": self.max_grad_norm, "reward_scale": self.reward_scale}
        for key, value in positive.items():
            if not value > 0:
                raise ValueError(f"{key} must be > 0, got {value}")
        unit = {"gamma": self.gamma, "lam": self.lam, "pc_gamma": self.pc_gamma}
        for key, value in unit.items():
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{key} must be in [0, 1], got {value}")
        if not 0.0 <= self.return_scale_decay < 1.0:
            raise ValueError(f"return_scale_decay must be in [0, 1), got {self.return_scale_decay}")
        if not (self.return_scale_floor > 0 and math.isfinite(self.return_scale_floor)):
            raise ValueError(f"return_scale_floor must be a finite number > 0, got {self.return_scale_floor}")
        if self.epsilon >= 1.0:
            raise ValueError(f"epsilon must be < 1 so that 1 - epsilon > 0, got {self.epsilon}")
        weights = {"value_loss_weight": self.value_loss_weight, "entropy_weight": self.entropy_weight,
                   "pc_loss_weight": self.pc_loss_weight, "shaping_weight": self.shaping_weight}
        if self.entropy_final_weight is not None:
            weights["entropy_final_weight"] = self.entropy_final_weight
        for key, value in weights.items():
            if not (isinstance(value, (int, float)) and value >= 0 and math.isfinite(value)):
                raise ValueError(f"{key} must be a finite number >= 0, got {value!r}")
        counts = {"unroll_length": self.unroll_length, "batch_size": self.batch_size, "b_M": self.b_M,
                  "b_K": self.b_K, "heads": self.heads, "attention_head_dim": self.attention_head_dim,
                  "pc_n_step": self.pc_n_step, "t_tar": self.t_tar, "t_sync": self.t_sync,
                  "fc_width": self.fc_width, "pc_channels": self.pc_channels,
                  "ego_radius_cubes": self.ego_radius_cubes, "ego_pool_cubes": self.ego_pool_cubes}
        for key, value in counts.items():
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{key} must be an integer >= 1, got {value!r}")
        if self.batch_size % self.unroll_length != 0:
            raise ValueError(f"batch_size ({self.batch_size} transitions) must be a multiple of "
                             f"unroll_length ({self.unroll_length}); e.g. batch_size="
                             f"{max(1, round(self.batch_size / self.unroll_length)) * self.unroll_length}")

    def _check_shapes(self) -> None:
        for key, value, size in (("conv_channels", self.conv_channels, 2), ("ego_channels", self.ego_channels, 2),
                                 ("attention_grid", self.attention_grid, 3)):
            if len(value) != size or not all(isinstance(v, int) and v >= 1 for v in value):
                raise ValueError(f"{key} must be {size} integers >= 1, got {value!r}")

    @property
    def sequences_per_batch(self) -> int:
        """B of a :class:`~disastervc.common.algos.batch.TrajectoryBatch`: batch_size // unroll_length."""
        return self.batch_size // self.unroll_length

    def lr_at(self, progress: float) -> float:
        """The learning rate at ``progress`` (0 = start, 1 = the budget; clamped) under ``lr_schedule``."""
        if self.lr_schedule == "constant":
            return self.lr
        done = min(max(progress, 0.0), 1.0)
        return self.lr * (1.0 - (1.0 - LINEAR_LR_FINAL_FRACTION) * done)

    def entropy_weight_at(self, progress: float) -> float:
        """The entropy weight at ``progress`` (0 = start, 1 = the budget; clamped): ``entropy_weight``
        throughout, or linear to ``entropy_final_weight`` where that is set."""
        if self.entropy_final_weight is None:
            return self.entropy_weight
        done = min(max(progress, 0.0), 1.0)
        return self.entropy_weight + (self.entropy_final_weight - self.entropy_weight) * done

    @property
    def per_move_policy(self) -> bool:
        """True when the policy scores move-table rows (``ego``), False for the factorised components."""
        return self.architecture == "ego"

    @property
    def needs_target_network(self) -> bool:
        """True when the learner keeps a second model copy (the target policy or PC bootstrap)."""
        return self.use_target

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (lists for tuples) that survives ``torch.load(weights_only=True)`` and JSON."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> AlgoConfig:
        """Inverse of :meth:`to_dict` (a checkpoint's record): unknown keys and values of the wrong type
        raise ConfigError (a ValueError) naming them and listing the valid ones."""
        return build_dataclass(cls, values, where="algo")


_PRESETS: dict[str, dict[str, Any]] = {
    # everything on: RER, target network, GAE-V-trace with the clipped target surrogate, MHRA, PC
    "drl-disastervc": {},
    # IMPALA: V-trace (eq 1), each batch used once, no target network, plain CNN
    "impala": {"surrogate": "vtrace", "use_rer": False, "b_M": 1, "b_K": 1, "use_target": False,
               "use_mhra": False, "use_pc": False},
    # IMPACT: circular buffer replayed b_K times and the target-clipped surrogate; its advantage is
    # V-trace's truncated sum with target ratios, which is eq 11 with lambda = 1
    "impact": {"lam": 1.0, "use_mhra": False, "use_pc": False},
    # CA2C: synchronous advantage actor-critic on fresh on-policy batches with n-step returns
    "ca2c": {"surrogate": "nstep", "use_rer": False, "b_M": 1, "b_K": 1, "use_target": False,
             "use_mhra": False, "use_pc": False},
}


def make_algo_config(name: str, **overrides: Any) -> AlgoConfig:
    """The preset ``name`` (one of ``ALGO_NAMES``) with ``overrides`` applied, e.g. the ablations
    ``make_algo_config("drl-disastervc", use_pc=False)`` or ``heads=8, b_K=2``."""
    if name not in _PRESETS:
        raise ValueError(f"unknown algorithm {name!r}; valid names: {ALGO_NAMES}")
    valid = {f.name for f in dataclasses.fields(AlgoConfig)} - {"name"}
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise ValueError(f"unknown AlgoConfig overrides {unknown}; valid: {sorted(valid)}")
    return build_dataclass(AlgoConfig, {"name": name, **_PRESETS[name], **overrides}, where="algo")
