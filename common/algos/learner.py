"""The central learner of Algorithm 2 as a pure object: ``update(batch) -> stats``.

No sockets or files: a single-process trainer and the distributed learner service both feed it
:class:`TrajectoryBatch` es (from an RER or fresh) and publish what it returns. Its one thread is the
target network's forward pass on a CPU core the learner's torch threads leave free
(:func:`overlaps_target_pass`).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import os
import warnings
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from disastervc.common.algos import losses
from disastervc.common.algos.batch import TrajectoryBatch
from disastervc.common.algos.config import AlgoConfig
from disastervc.common.algos.distributions import ActionLayout, action_triple, flat_move_index, joint_log_prob
from disastervc.common.algos.normalization import ReturnScale
from disastervc.common.algos.objectives import PolicyTerms, pixel_control_term, policy_terms
from disastervc.common.models.ego import EgoNet
from disastervc.common.models.network import DisasterVCNet, ModelOutput, build_model

CHECKPOINT_FORMAT = 3
"""3: the observation's channel 0 gives every UV its own marker (DisasterSim's second reading), the
config names its ``architecture`` and the models carry a ``return_scale`` buffer. A policy of format 1
or 2 was trained on the first encoding (every UV 1.0, obstacles 0.5) and would read today's
observations wrongly, so it is refused."""


def check_checkpoint_format(state: dict[str, Any]) -> None:
    """Raise ValueError unless ``state`` (a :meth:`Learner.state_dict`) fits this version's networks."""
    found = state.get("format")
    if found in (1, 2):
        raise ValueError(f"checkpoint format {found} was trained on the first observation encoding (every UV "
                         "written as 1.0, obstacles 0.5), which today's observations no longer use: train it again")
    if found != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint format {found!r} is not {CHECKPOINT_FORMAT}")


@dataclass(frozen=True)
class LearnerStats:
    """What one update did; all plain floats so that any logger or the wire can carry them."""

    total_loss: float
    policy_loss: float
    value_loss: float
    entropy: float
    """Mean joint entropy of eq 14 (the bonus, before its weight)."""
    pc_loss: float
    """Eq 16 (0 without pixel control)."""
    grad_norm: float
    """Global gradient norm before clipping."""
    mean_ratio: float
    clip_fraction: float
    transitions: float
    mean_reward: float
    """Mean raw env reward of the batch."""
    policy_lag: float
    """Mean of (current weight version - the version that acted)."""
    return_scale: float
    """What the scaled rewards were divided by (1 without ``reward_normalization``)."""

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


def _tensor(array: np.ndarray) -> torch.Tensor:
    """A CPU tensor on ``array``'s memory, without a copy where it is contiguous.

    A read-only array (a batch decoded straight from its ZeroMQ frames) is shared too: torch warns
    that it cannot mark the tensor read-only, and nothing in :meth:`Learner.update` writes into its
    inputs (tests/test_learner.py updates on read-only batches and checks they are unchanged)."""
    array = np.ascontiguousarray(array)
    if array.flags.writeable:
        return torch.from_numpy(array)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable", category=UserWarning)
        return torch.from_numpy(array)


def make_optimizer(config: AlgoConfig, parameters: Sequence[nn.Parameter]) -> torch.optim.Optimizer:
    if config.optimizer == "rmsprop":  # IMPALA's settings
        return torch.optim.RMSprop(parameters, lr=config.lr, alpha=0.99, eps=0.01)
    return torch.optim.Adam(parameters, lr=config.lr)


def overlaps_target_pass(device: torch.device, target_network: bool) -> bool:
    """Whether the target network's forward pass runs beside the online one, in a thread of its own: on a
    CPU with a core that the learner's torch threads leave free. The two passes read the same batch and
    neither needs the other's result, and each op runs on its calling thread, so the results are the ones
    of the serial order, only sooner. A GPU runs both on one stream anyway, and with every core already in
    the learner's thread pool a second pass would only contend with it. Measured on this project's 2-core
    machine, full model in a 1-actor cluster, 3 A/B pairs: 443-453 transitions/s against 405-427 serial
    (+8%); 2 torch threads instead made the learner slower than 1 (514 against 631 transitions/s)."""
    return target_network and device.type == "cpu" and torch.get_num_threads() < (os.cpu_count() or 1)


@functools.cache
def _target_pass_thread() -> ThreadPoolExecutor:
    """The process's one thread for target passes (shared, so that a Learner stays copyable)."""
    return ThreadPoolExecutor(1, "target-pass")


class Learner:
    """Online model, optional target copy (policy, value and PC together) and optimizer."""

    def __init__(self, config: AlgoConfig, obs_shape: Sequence[int], n_uvs: int, action_dims: Sequence[int],
                 device: str | torch.device = "cpu") -> None:
        self.config = config
        self.obs_shape = tuple(int(v) for v in obs_shape)
        self.n_uvs = int(n_uvs)
        self.action_dims = action_triple(action_dims)
        self.device = torch.device(device)
        self.layout = ActionLayout(self.action_dims, config.per_move_policy)
        self.model: DisasterVCNet | EgoNet = build_model(self.obs_shape, self.n_uvs, self.action_dims, config)
        self.model.to(self.device)
        self.target_model: DisasterVCNet | EgoNet | None = None
        if config.needs_target_network:
            self.target_model = copy.deepcopy(self.model).requires_grad_(False).eval()
        self.optimizer = make_optimizer(config, list(self.model.parameters()))
        self.return_scale = ReturnScale(config.return_scale_decay, config.return_scale_floor)
        self.updates = 0
        self.skipped_updates = 0
        """Updates whose loss or gradient norm was not finite: no step was taken (not counted in updates)."""
        self.weight_version = 0
        self.target_synced_at = 0
        self.published_at = 0
        self.entropy_weight = config.entropy_weight_at(0.0)
        """The entropy weight now (``entropy_final_weight``'s schedule; set by :meth:`set_progress`)."""
        self.overlap_target_pass = overlaps_target_pass(self.device, self.target_model is not None)

    # -- Algorithm 2, lines 6-15 -------------------------------------------------------------------------
    def update(self, batch: TrajectoryBatch, first_use: bool = True) -> LearnerStats:
        """One gradient step on ``batch`` (Algorithm 2, lines 6-9), then the target sync every t_tar.

        ``first_use``: whether this is the batch's first use; only then are its returns folded into the
        return normaliser, so a batch replayed b_K times by the RER counts once, like a fresh one.

        ``batch`` is trusted: in-process batches come from a RolloutWorker, and the services run
        ``TrajectoryBatch.validate`` on what arrives from the wire before it gets here (once, not once
        per use of a replayed batch)."""
        data = {name: _tensor(array).to(self.device) for name, array in batch.arrays().items()}
        T, B = batch.unroll_length, batch.n_sequences
        loss_terms, terms = self._losses(data, T, B, first_use)
        total = losses.total_loss(loss_terms, self.config, self.entropy_weight)
        grad_norm = self._step(total)
        if not np.isfinite(grad_norm):  # one bad batch must not make every parameter NaN
            self.skipped_updates += 1
        else:
            self.updates += 1
            if self.target_model is not None and self.updates % self.config.t_tar == 0:
                self.sync_target()
        return LearnerStats(
            total_loss=total.item(), policy_loss=loss_terms.policy.item(), value_loss=loss_terms.value.item(),
            entropy=loss_terms.entropy.item(), pc_loss=loss_terms.pixel_control.item(), grad_norm=grad_norm,
            mean_ratio=terms.mean_ratio, clip_fraction=terms.clip_fraction, transitions=float(T * B),
            mean_reward=float(batch.rewards.mean()),
            policy_lag=float(np.mean(self.weight_version - batch.weight_version)),
            return_scale=self.return_scale.scale if self.config.reward_normalization else 1.0)

    def _losses(self, data: dict[str, torch.Tensor], T: int, B: int,
                first_use: bool) -> tuple[losses.LossTerms, PolicyTerms]:
        obs_flat = data["obs"].reshape((T + 1) * B, *self.obs_shape)
        self.model.train()
        prepared = self.model.prepare(obs_flat)  # once for the online and the target network
        target_pass = _target_pass_thread().submit(self._target_outputs_with_threads, torch.get_num_threads(),
                                                   obs_flat, prepared) if self.overlap_target_pass else None
        online = self.model(obs_flat, compute_pc=False, prepared=prepared)  # meanwhile, where it overlaps
        target_logits, bootstrap_max_q = (target_pass.result() if target_pass is not None
                                          else self._target_outputs(obs_flat, online, prepared))
        logits = online.logits.reshape(T + 1, B, *online.logits.shape[1:])[:T]
        values = online.value.reshape(T + 1, B)
        policy_actions = self.layout.policy_actions(data["actions"], self.n_uvs)
        learner_logp = joint_log_prob(logits, policy_actions, self.layout.dims)
        target_logp = joint_log_prob(target_logits.reshape(T + 1, B, *logits.shape[2:])[:T], policy_actions,
                                     self.layout.dims)
        rewards = data["rewards"] * self.config.reward_scale
        discounts = self.config.gamma * (~data["dones"]).to(rewards.dtype)
        if self.config.reward_normalization:
            if first_use:
                self.return_scale.update(rewards, discounts)
            rewards = rewards / self.return_scale.scale
        terms = policy_terms(self.config, learner_logp, data["behaviour_logp"], target_logp, rewards,
                             discounts, values)
        pc_loss = torch.zeros((), device=self.device)
        if self.model.pixel_control is not None and bootstrap_max_q is not None:
            moves = flat_move_index(data["actions"], self.n_uvs, self.action_dims).reshape(T * B, self.n_uvs)
            q_taken = self.model.pixel_control.q_for_moves(online.hidden[:T * B], moves)
            pc_loss = pixel_control_term(self.config, data["obs"], data["dones"],
                                         q_taken.reshape(T, B, *q_taken.shape[1:]),
                                         bootstrap_max_q.reshape(T + 1, B, *bootstrap_max_q.shape[1:]),
                                         self.model.pc_cell_shape)
        return losses.LossTerms(policy=terms.policy_loss, value=losses.value_loss(values[:T], terms.value_targets),
                                entropy=losses.entropy_bonus(logits, self.layout.dims), pixel_control=pc_loss), terms

    def _target_outputs_with_threads(self, threads: int, obs_flat: torch.Tensor, prepared: Any
                                     ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """:meth:`_target_outputs` in the target-pass thread, with the caller's torch thread count (a
        new thread starts with torch's default, not the count the process set)."""
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
        return self._target_outputs(obs_flat, None, prepared)

    @torch.no_grad()
    def _target_outputs(self, obs_flat: torch.Tensor, online: ModelOutput | None, prepared: Any
                        ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """pi_tar's logits (N, U, sum dims) and the PC bootstrap max_a Q (N, U, z, x, y) of every
        observation: the target network's, or without one the online network's, detached (``online`` is
        read only then). Runs in the target-pass thread where there is one; no_grad is per thread."""
        if self.target_model is None:
            assert online is not None
            model, logits, hidden = self.model, online.logits.detach(), online.hidden
        else:
            model = self.target_model
            target = model(obs_flat, compute_pc=False, prepared=prepared)
            logits, hidden = target.logits, target.hidden
        head = model.pixel_control
        return logits, None if head is None else head.max_q(hidden)

    def _step(self, total: torch.Tensor) -> float:
        """The gradient step; none (and NaN or inf returned) where the loss or gradient norm is not finite."""
        self.optimizer.zero_grad(set_to_none=True)
        if not bool(torch.isfinite(total)):
            return float("nan")
        total.backward()
        grad_norm = nn.utils.clip_grad_norm_(self.model.parameters(), self.config.max_grad_norm)
        if not bool(torch.isfinite(grad_norm)):
            self.optimizer.zero_grad(set_to_none=True)
            return float(grad_norm)
        self.optimizer.step()
        return float(grad_norm)

    def set_progress(self, progress: float) -> None:
        """Set the optimizer's learning rate for the run's ``progress`` (0..1) by ``lr_schedule``, and the
        entropy weight by ``entropy_final_weight``."""
        self.entropy_weight = self.config.entropy_weight_at(progress)
        lr = self.config.lr_at(progress)
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def sync_target(self) -> None:
        """Target network <- online network (Algorithm 2, line 13)."""
        if self.target_model is None:
            raise RuntimeError(f"config {self.config.name!r} has use_target=False: no target network to sync")
        self.target_model.load_state_dict(self.model.state_dict())
        self.target_synced_at = self.updates

    # -- publishing weights to actors (Algorithm 2, lines 14-15) ------------------------------------------
    def should_publish(self) -> bool:
        """True once every t_sync updates, until :meth:`publish_weights` is called."""
        return self.updates > self.published_at and self.updates % self.config.t_sync == 0

    def publish_weights(self) -> tuple[int, dict[str, np.ndarray]]:
        """Increment the weight version; return it with a CPU numpy copy of the acting model's state."""
        self.weight_version += 1
        self.published_at = self.updates
        return self.weight_version, self.weights()

    def weights(self) -> dict[str, np.ndarray]:
        """CPU numpy copy of the online model's state (what :class:`ActorPolicy` loads), its
        ``return_scale`` buffer set to the divisor of the rewards now, so that an actor can read the
        value head in reward units (it bootstraps truncated episodes with it)."""
        self._stamp_return_scale()
        return {name: t.detach().cpu().numpy().copy() for name, t in self.model.state_dict().items()}

    def _stamp_return_scale(self) -> None:
        scale = self.return_scale.scale if self.config.reward_normalization else 1.0
        self.model.return_scale.fill_(scale)

    # -- checkpoints ----------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything to resume: tensors, numbers, strings, lists and dicts only, so that
        ``torch.load(path, weights_only=True)`` reads it back."""
        self._stamp_return_scale()
        return {
            "format": CHECKPOINT_FORMAT, "config_name": self.config.name, "config": self.config.to_dict(),
            "obs_shape": list(self.obs_shape), "n_uvs": self.n_uvs, "action_dims": list(self.action_dims),
            "model": self.model.state_dict(),
            "target": None if self.target_model is None else self.target_model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "return_scale": self.return_scale.state_dict(),
            "counters": {"updates": self.updates, "weight_version": self.weight_version,
                         "target_synced_at": self.target_synced_at, "published_at": self.published_at},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output; a checkpoint of another algorithm or shape raises ValueError."""
        check_checkpoint_format(state)
        mine = {"config_name": self.config.name, "obs_shape": list(self.obs_shape), "n_uvs": self.n_uvs,
                "action_dims": list(self.action_dims)}
        for key, value in mine.items():
            if state.get(key) != value:
                raise ValueError(f"checkpoint {key} is {state.get(key)!r}, this learner has {value!r}")
        self.model.load_state_dict(state["model"])
        if (state["target"] is None) != (self.target_model is None):
            raise ValueError("checkpoint and learner disagree on having a target network (use_target)")
        if self.target_model is not None:
            self.target_model.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        if "return_scale" in state:  # older checkpoints have none: start the average afresh
            self.return_scale.load_state_dict(state["return_scale"])
        counters = state["counters"]
        self.updates = int(counters["updates"])
        self.weight_version = int(counters["weight_version"])
        self.target_synced_at = int(counters["target_synced_at"])
        self.published_at = int(counters["published_at"])

    @classmethod
    def from_state_dict(cls, state: dict[str, Any], device: str | torch.device = "cpu") -> Learner:
        """A learner rebuilt from a checkpoint alone (its config, shapes and weights)."""
        learner = cls(AlgoConfig.from_dict(state["config"]), state["obs_shape"], state["n_uvs"],
                      state["action_dims"], device=device)
        learner.load_state_dict(state)
        return learner
