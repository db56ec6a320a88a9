"""DisasterSim's batched core as a ``gymnasium.vector.VectorEnv``, for RLlib's side of the bench.

RLlib's env runners step a vector env; given separate single envs they pay a Python step and an
18-key info dict per env per step, where our actors step all their envs in one call. This wraps the
same :class:`~disastervc.common.sim.core.SimCore` our actors' :class:`BatchedDisasterSim` wraps, so
both sides pay the same simulator cost, with infos only at an episode's end.

Autoreset is gymnasium's "next step" mode, the one RLlib's ``SingleAgentEnvRunner`` reads: the step
in which an env's episode ends returns its final observation; the next step returns the first
observation of its new episode, with reward 0 and neither flag, and ignores that env's action. The core
steps every env at once, so an env waiting for its reset is stepped with the others and then put back
at its start state (the dynamics are deterministic: the start state is always the same).

An optional episode log gets one JSON line per finished episode (wall-clock time and eqs 4-7), as
our actors' logs do, which the time-to-xi race reads (xi_race).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector.utils import batch_space

from disastervc.common.sim.core import SimCore
from disastervc.common.sim.env import action_space_for, observation_space_for
from disastervc.common.sim.scene import load_scene

METRIC_NAMES = ("zeta", "sigma", "kappa", "xi", "energy_kj")
"""Infos of an env whose episode ended in the step (``name`` and gymnasium's ``_name`` mask)."""


class VectorDisasterSim(gym.vector.VectorEnv):
    """``num_envs`` DisasterSim envs of ``scene`` stepped in one call (see the module docstring)."""

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}

    def __init__(self, scene: str, num_envs: int, episode_log: str | Path | None = None, **params: Any) -> None:
        self.scene = load_scene(scene)
        self.num_envs = int(num_envs)
        self.core = SimCore(self.scene, self.scene.sim_params(**params), n_envs=self.num_envs)
        self.single_observation_space = observation_space_for(self.core)
        self.single_action_space = action_space_for(self.core)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.n_uvs = self.core.n_uvs
        self.episode_log = Path(episode_log) if episode_log else None
        self._obs = np.zeros(self.observation_space.shape, dtype=np.float32)
        self._pending_reset = np.zeros(self.num_envs, dtype=bool)

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """Every env at its start state (the dynamics have no randomness: ``seed`` seeds only the spaces)."""
        if seed is not None:
            first = seed if isinstance(seed, int) else seed[0]
            self.action_space.seed(first)
            self.observation_space.seed(first)
        self.core.reset(np.ones(self.num_envs, dtype=bool))
        self._pending_reset[:] = False
        self.core.write_observation(self._obs)
        return self._obs.copy(), {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        triples = np.asarray(actions, dtype=np.int64).reshape(self.num_envs, self.n_uvs, 3)
        slot = self.core.step(triples)
        starting = self._pending_reset
        if starting.any():
            self.core.reset(starting)  # their step belonged to no episode: back to the start state
        terminated = slot.terminated & ~starting
        truncated = slot.truncated & ~starting
        rewards = np.where(starting, 0.0, slot.reward)
        done = terminated | truncated
        self.core.write_observation(self._obs)  # the final observation of the envs that ended
        infos: dict[str, Any] = {}
        if done.any():
            metrics = self.core.metrics()
            for name in METRIC_NAMES:
                infos[name] = np.where(done, getattr(metrics, name), 0.0)
                infos[f"_{name}"] = done.copy()
            self._log_episodes(done, metrics)
            self.core.reset(done)  # their next step returns their new episode's first observation
        self._pending_reset = done
        return self._obs.copy(), rewards, terminated, truncated, infos

    def _log_episodes(self, done: np.ndarray, metrics: Any) -> None:
        if self.episode_log is None:
            return
        now, pid = round(time.time(), 3), os.getpid()
        text = "".join(json.dumps({"time": now, "pid": pid, **{name: float(getattr(metrics, name)[row])
                                                               for name in METRIC_NAMES}}) + "\n"
                       for row in np.flatnonzero(done))
        with self.episode_log.open("a", encoding="utf-8") as log:  # one write: whole lines between writers
            log.write(text)
