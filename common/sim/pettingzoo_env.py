"""DisasterSim as a PettingZoo ``ParallelEnv``: one agent per UV, for multi-agent learners.

It wraps one :class:`~disastervc.common.sim.env.DisasterSimEnv`, so the physics and the numbers are
those of the Gymnasium env::

    from disastervc.common.sim import parallel_env
    env = parallel_env(scene="city-earthquake", snr0_db=15.0)
    observations, infos = env.reset(seed=0)
    while env.agents:
        actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv

from disastervc.common.sim.env import DEFAULT_SCENE, DisasterSimEnv
from disastervc.common.sim.scene import Scene

AgentID = str


class DisasterSimParallelEnv(ParallelEnv[AgentID, np.ndarray, np.ndarray]):
    """The DisasterSim team task with one PettingZoo agent per UV.

    ## Agents
    ``uv_0`` ... ``uv_{U-1}``, in the scene's UV order (which is also the order in which UVs sharing
    a PoI collect from it within a slot).

    ## Action space (per agent)
    ``MultiDiscrete([n_polar, n_azimuth, n_distance])``: that UV's triple of the Gymnasium env's
    action (see :class:`DisasterSimEnv`). Every live agent must act every step; actions given for
    agents that are no longer live are ignored.

    ## Observation space (per agent)
    The shared global voxel state, the same ``Box(0, high, (2, Z, X, Y), float32)`` as the Gymnasium
    env (each agent gets its own copy of the array). ``state()`` returns it too.

    ## Rewards
    The team reward of eq 9, the same number for every agent.

    ## Termination and truncation
    An agent is terminated when its UV is depleted (it can do nothing more: it hovers, collects
    nothing and is no longer part of ``agents``); when every UV is depleted every agent is terminated.
    The survivors are truncated when T slots have passed.

    ## Info (per agent)
    The Gymnasium env's ``info`` (running eqs 4-7 metrics, reward terms, per-UV arrays) plus
    ``uv_index``. The dict is a shallow copy per agent; the arrays in it are shared.

    ## Arguments
    ``parallel_env(scene="city-earthquake", render_mode=None, **params)`` as for the Gymnasium env.
    """

    metadata = {"name": "disastervc_disastersim_v0", "render_modes": ["rgb_array"], "render_fps": 4,
                "is_parallelizable": True}

    def __init__(self, scene: str | Path | Scene = DEFAULT_SCENE, render_mode: str | None = None,
                 **params: Any) -> None:
        self._env = DisasterSimEnv(scene, render_mode=render_mode, **params)
        self.render_mode = render_mode
        self.possible_agents: list[AgentID] = [f"uv_{i}" for i in range(self._env.core.n_uvs)]
        self.agents: list[AgentID] = []
        self._uv_index = {agent: i for i, agent in enumerate(self.possible_agents)}
        p = self._env.params
        self.state_space: spaces.Box = self._env.observation_space
        self.observation_spaces = {agent: self._env.observation_space for agent in self.possible_agents}
        self.action_spaces = {agent: spaces.MultiDiscrete(np.array([p.n_polar, p.n_azimuth, p.n_distance]))
                              for agent in self.possible_agents}
        self._state = np.zeros(self.state_space.shape, dtype=np.float32)

    @property
    def unwrapped(self) -> DisasterSimParallelEnv:
        return self

    @property
    def gym_env(self) -> DisasterSimEnv:
        """The single-agent Gymnasium env this wraps (its ``core``, ``scene``, ``trajectory_m``)."""
        return self._env

    def observation_space(self, agent: AgentID) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: AgentID) -> spaces.MultiDiscrete:
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[AgentID, np.ndarray], dict[AgentID, dict[str, Any]]]:
        observation, info = self._env.reset(seed=seed, options=options)
        if seed is not None:  # distinct, reproducible streams for each agent's action sampling
            for i, agent in enumerate(self.possible_agents):
                self.action_spaces[agent].seed(seed + i)
        self.agents = list(self.possible_agents)
        self._state = observation
        return self._per_agent(observation, self.agents), self._infos(info, self.agents)

    def step(self, actions: dict[AgentID, np.ndarray]) -> tuple[
            dict[AgentID, np.ndarray], dict[AgentID, float], dict[AgentID, bool], dict[AgentID, bool],
            dict[AgentID, dict[str, Any]]]:
        if not self.agents:
            raise RuntimeError("step() called with no live agents: call reset() first")
        live = list(self.agents)
        observation, reward, terminated, truncated, info = self._env.step(self._joint_action(actions, live))
        depleted = self._env.core.uv_depleted[0]
        terminations = {agent: bool(terminated or depleted[self._uv_index[agent]]) for agent in live}
        truncations = {agent: bool(truncated) and not terminations[agent] for agent in live}
        self.agents = [agent for agent in live if not (terminations[agent] or truncations[agent])]
        self._state = observation
        return (self._per_agent(observation, live), dict.fromkeys(live, reward), terminations, truncations,
                self._infos(info, live))

    def state(self) -> np.ndarray:
        """The global voxel state (2, Z, X, Y) after the last reset or step."""
        return self._state.copy()

    def render(self) -> np.ndarray | None:
        return self._env.render()

    def close(self) -> None:
        self._env.close()

    def _joint_action(self, actions: dict[AgentID, np.ndarray], live: list[AgentID]) -> np.ndarray:
        unknown = sorted(set(actions) - set(self.possible_agents))
        if unknown:
            raise ValueError(f"actions for unknown agents {unknown}; agents are {self.possible_agents}")
        missing = [agent for agent in live if agent not in actions]
        if missing:
            raise ValueError(f"no action for live agents {missing}")
        # a depleted UV ignores its action, so the UVs that left get a hover
        joint = np.zeros((len(self.possible_agents), 3), dtype=np.int64)
        for agent in live:
            triple = np.asarray(actions[agent])
            if triple.shape != (3,) or not self.action_spaces[agent].contains(triple):
                raise ValueError(f"action {triple.tolist()} of {agent} is outside "
                                 f"{self.action_spaces[agent]}")
            joint[self._uv_index[agent]] = triple
        return joint.reshape(-1)

    @staticmethod
    def _per_agent(observation: np.ndarray, agents: list[AgentID]) -> dict[AgentID, np.ndarray]:
        return {agent: observation if i == 0 else observation.copy() for i, agent in enumerate(agents)}

    def _infos(self, info: dict[str, Any], agents: list[AgentID]) -> dict[AgentID, dict[str, Any]]:
        return {agent: {**info, "uv_index": self._uv_index[agent]} for agent in agents}


def parallel_env(scene: str | Path | Scene = DEFAULT_SCENE, render_mode: str | None = None,
                 **params: Any) -> DisasterSimParallelEnv:
    """The PettingZoo parallel DisasterSim env (PettingZoo's ``parallel_env()`` factory convention)."""
    return DisasterSimParallelEnv(scene, render_mode=render_mode, **params)
