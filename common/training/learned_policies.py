"""The learned algorithms as evaluation policies: ``dvc-eval --algo impala --checkpoint FILE``.

:func:`register_learned_policies` adds ``drl-disastervc``, ``impala``, ``impact`` and ``ca2c`` to the
evaluation registry; each loads a checkpoint written by the trainer or the learner service and samples
its actions from the trained stochastic policy with the episode's seed (``--policy-option greedy=true``
takes the most likely action of every UV's every component instead). :func:`evaluate_actor_policy` is
how both trainers score the policy they end with, by the same protocol as ``dvc-eval``.

Why sampled by default: the paper's policy is a product of independent categoricals per UV and
component (section 4.1.1), and its argmax can be a joint action the policy almost never takes: a
distance component at (0.3, 0.175, 0.175, 0.175, 0.175) puts 70% on flying, yet its mode hovers. On the
tiny scene a trained CA2C policy collected zeta 0.72 sampled and 0.42 greedy; a DRL-DisasterVC policy
0.6 against 0.08 (hover over the start). Sampling with the episode's seed is reproducible: the same
weights, seed and episodes give the same numbers.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from disastervc.common.algos.config import ALGO_NAMES
from disastervc.common.algos.policy import ActorPolicy
from disastervc.common.evaluation.evaluate import EvalResult, evaluate
from disastervc.common.evaluation.registry import POLICY_FACTORIES, PolicyError, register_policy
from disastervc.common.sim.env import DisasterSimEnv
from disastervc.common.sim.scene import Scene
from disastervc.common.training.checkpoint import CheckpointError, load_checkpoint


class LearnedPolicy:
    """A checkpoint's acting model behind the evaluation Policy protocol. ``source`` names where it
    came from in the error raised when the env's observations or actions are not the ones it learned."""

    def __init__(self, policy: ActorPolicy, greedy: bool = False, source: str = "the policy") -> None:
        self.policy = policy
        self.greedy = greedy
        self.source = source
        self.generator = torch.Generator().manual_seed(0)
        self.generators: list[torch.Generator] = []
        self.scene_name = "?"
        self._fits_checked = False

    def reset(self, scene: Scene, params: Any, seed: int) -> None:
        self.generator.manual_seed(int(seed))
        self.scene_name = scene.name

    def act(self, obs: np.ndarray, env: DisasterSimEnv) -> np.ndarray:
        if not self._fits_checked:
            self._check_fits(obs.shape, [int(n) for n in env.action_space.nvec], env.scene.name)
        actions, _ = self.policy.act(obs[None], self.generator, greedy=self.greedy)
        return actions[0]

    def reset_batch(self, scene: Scene, params: Any, seeds: Sequence[int]) -> None:
        """One generator per episode, seeded as :meth:`reset` seeds the one of a single episode."""
        self.generators = [torch.Generator().manual_seed(int(seed)) for seed in seeds]
        self.scene_name = scene.name

    def act_batch(self, obs: np.ndarray, action_nvec: Sequence[int]) -> np.ndarray:
        if not self._fits_checked:
            self._check_fits(obs.shape[1:], action_nvec, self.scene_name)
        actions, _ = self.policy.act(obs, self.generators, greedy=self.greedy)
        return actions

    def _check_fits(self, obs_shape: Sequence[int], action_nvec: Sequence[int], scene_name: str) -> None:
        trained = (self.policy.obs_shape, self.policy.action_dims * self.policy.n_uvs)
        given = (tuple(int(n) for n in obs_shape), tuple(int(n) for n in action_nvec))
        if given != trained:
            raise PolicyError(f"{self.source} was trained on observations {trained[0]} and actions {trained[1]}, "
                              f"but scene {scene_name!r} with these --param gives {given[0]} and {given[1]}: "
                              f"evaluate it on the scene and --param it was trained with")
        self._fits_checked = True


def load_learned_policy(algo: str, checkpoint: Path, device: str = "cpu", greedy: bool = False) -> LearnedPolicy:
    """The policy of ``checkpoint``, which must have been trained with ``algo``."""
    try:
        document = load_checkpoint(checkpoint, map_location="cpu")
    except CheckpointError as exc:
        raise PolicyError(str(exc)) from None
    trained = document["learner"]["config_name"]
    if trained != algo:
        raise PolicyError(f"checkpoint {checkpoint} was trained with {trained!r}, not {algo!r}")
    resolved = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device
    scene = f" (scene {document['scene']!r})" if isinstance(document.get("scene"), str) else ""
    return LearnedPolicy(ActorPolicy.from_learner_state(document["learner"], device=resolved), greedy=greedy,
                         source=f"checkpoint {checkpoint}{scene}")


def _builder(algo: str):  # noqa: ANN202 - a PolicyBuilder
    def build(checkpoint: Path | None, device: str, options: Mapping[str, Any]) -> LearnedPolicy:
        unknown = sorted(set(options) - {"greedy"})
        if unknown:
            raise PolicyError(f"algorithm {algo!r}: unknown option {', '.join(unknown)}; known: greedy")
        assert checkpoint is not None
        return load_learned_policy(algo, checkpoint, device, greedy=bool(options.get("greedy", False)))
    return build


def register_learned_policies() -> None:
    """Register every learned algorithm once (later calls do nothing)."""
    for name in ALGO_NAMES:
        if name not in POLICY_FACTORIES:
            register_policy(name, _builder(name), needs_checkpoint=True,
                            description=f"{name} from a checkpoint, sampled actions")


def evaluate_actor_policy(policy: ActorPolicy, scene: Scene, episodes: int, params: Mapping[str, Any],
                          seed: int = 0, greedy: bool = False, algo: str = "trained") -> EvalResult:
    """``episodes`` episodes of ``policy`` on ``scene`` (``params``: SimParams overrides) by the protocol of
    :func:`~disastervc.common.evaluation.evaluate.evaluate`: episode i samples with seed ``seed + i``.

    All or nothing, as a trainer's summary needs it: a Ctrl-C during the episodes raises KeyboardInterrupt
    (``dvc-eval`` keeps a partial evaluation instead)."""
    result = evaluate(lambda: LearnedPolicy(policy, greedy=greedy), scene, episodes, seed=seed, params=params,
                      progress=False, algo=algo)
    if result.interrupted:
        raise KeyboardInterrupt
    return result
