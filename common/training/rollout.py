"""Actor-side experience collection (Algorithm 1 of the paper): unroll a batch of envs for n steps with
the actor's copy of the policy and package the result as a TrajectoryBatch."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from disastervc.common.algos.batch import TrajectoryBatch
from disastervc.common.algos.policy import ActorPolicy
from disastervc.common.sim.batched import BatchedDisasterSim, BatchStepInfo, FinishedEpisode


@dataclass
class RolloutTiming:
    """Seconds spent in env stepping and in policy inference during one unroll."""

    env_s: float = 0.0
    policy_s: float = 0.0


class RolloutWorker:
    """Unrolls ``envs`` for ``unroll_length`` steps at a time, carrying the last observation across
    unrolls so that consecutive batches continue the same episodes.

    Each step's observation is copied into the batch at once, so ``envs`` may be made with
    ``copy=False`` (their buffer handed out as it is): one 2 MB copy fewer per step of 10 city envs,
    about 4 of an unroll's 125 ms."""

    def __init__(self, envs: BatchedDisasterSim, policy: ActorPolicy, unroll_length: int, seed: int) -> None:
        if unroll_length < 1:
            raise ValueError(f"unroll_length must be at least 1, got {unroll_length}")
        self.envs = envs
        self.policy = policy
        self.unroll_length = unroll_length
        self.generator = torch.Generator().manual_seed(seed)
        self._obs = envs.reset(seed=seed).copy()
        self.env_steps = 0
        n, shape, components = envs.n_envs, envs.obs_shape, envs.env_spec.n_action_components
        self._obs_buffer_shape = (unroll_length + 1, n, *shape)
        self._actions = np.zeros((unroll_length, n, components), dtype=np.int64)
        self._rewards = np.zeros((unroll_length, n), dtype=np.float32)
        self._logp = np.zeros((unroll_length, n), dtype=np.float32)
        self._dones = np.zeros((unroll_length, n), dtype=bool)
        self._shaping = float(policy.config.shaping_weight)
        self._potential = self._phi(envs.data_distance_m()) if self._shaping else None  # Phi of self._obs

    def collect(self) -> tuple[TrajectoryBatch, list[FinishedEpisode], RolloutTiming]:
        """One unroll; returns fresh arrays (the batch may be sent or stored while the next is made).

        Where an episode was truncated after step t (its T slots ran out), ``rewards[t]`` is the env
        reward plus gamma V(s_final) of the final state, by the acting policy's value head in reward
        units (:meth:`ActorPolicy.value_in_reward_units`), and ``dones[t]`` is True: the learner cuts the
        return there as at a termination, so it bootstraps from the state the episode really ended in,
        not from the next episode's first state and not from zero (the observation does not show the
        slot, so the end of the T slots is not part of the state). At a termination nothing is added.
        With ``shaping_weight`` > 0 every reward also carries the shaping term F = gamma Phi(s') - Phi(s)
        (see AlgoConfig.shaping_weight).

        The observations go straight into a new array that the batch then owns: cheaper than filling
        one buffer and copying it out (32 MB on city-earthquake), the largest cost of an actor outside
        its env and policy."""
        timing = RolloutTiming()
        finished: list[FinishedEpisode] = []
        obs_buffer = np.empty(self._obs_buffer_shape, dtype=np.float32)
        obs_buffer[0] = self._obs
        version = self.policy.version
        for t in range(self.unroll_length):
            started = time.perf_counter()
            actions, logp = self.policy.act(obs_buffer[t], self.generator)
            stepped = time.perf_counter()
            obs, rewards, terminated, truncated, info = self.envs.step(actions, distances=bool(self._shaping))
            timing.policy_s += stepped - started
            timing.env_s += time.perf_counter() - stepped
            obs_buffer[t + 1] = obs
            self._actions[t] = actions
            self._rewards[t] = rewards
            if info.truncated_obs is not None:  # bootstrap where the T slots ran out (not part of the state)
                started = time.perf_counter()
                bootstrap = self.policy.value_in_reward_units(info.truncated_obs)
                self._rewards[t, info.truncated_rows] += self.policy.config.gamma * bootstrap
                timing.policy_s += time.perf_counter() - started
            self._logp[t] = logp
            self._dones[t] = terminated | truncated
            if self._potential is not None:
                self._rewards[t] += self._shaped(terminated, truncated, info)
            finished.extend(info.finished)
        self._obs = obs_buffer[-1].copy()
        self.env_steps += self.unroll_length * self.envs.n_envs
        batch = TrajectoryBatch(obs=obs_buffer, actions=self._actions.copy(),
                                rewards=self._rewards.copy(), behaviour_logp=self._logp.copy(),
                                dones=self._dones.copy(),
                                weight_version=np.full(self.envs.n_envs, version, dtype=np.int64))
        return batch, finished, timing

    def _phi(self, distance_m: np.ndarray) -> np.ndarray:
        """Phi(s) (N,) of the shaping (AlgoConfig.shaping_weight) from distances to data (N, U)."""
        return -self._shaping * distance_m.mean(axis=1) / self.envs.params.l_max_m

    def _shaped(self, terminated: np.ndarray, truncated: np.ndarray, info: BatchStepInfo) -> np.ndarray:
        """F = gamma Phi(s') - Phi(s) of the slot just played (Phi = 0 at a termination), and Phi of the
        states the envs are in now (a new episode's first state where one ended)."""
        assert self._potential is not None and info.final_data_distance_m is not None
        after = self._phi(info.final_data_distance_m)
        shaped = self.policy.config.gamma * np.where(terminated, 0.0, after) - self._potential
        ended = terminated | truncated
        self._potential = np.where(ended, self._phi(self.envs.data_distance_m()), after) if ended.any() else after
        return shaped
