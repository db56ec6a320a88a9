"""The learned algorithms as evaluation policies: ``dvc-eval --algo impala --checkpoint FILE``.

:func:`register_learned_policies` adds ``drl-disastervc``, ``impala``, ``impact`` and ``ca2c`` to the
evaluation registry; each loads a checkpoint written by the trainer or the learner service and samples
its actions from the trained stochastic policy with the episode's seed (``--policy-option greedy=true``
takes the most likely action of every UV's every component instead; see
:mod:`disastervc.common.training.evaluation` for why sampling is the default).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from disastervc.common.algos.config import ALGO_NAMES
from disastervc.common.algos.policy import ActorPolicy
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
        self._fits_checked = False

    def reset(self, scene: Scene, params: Any, seed: int) -> None:
        self.generator.manual_seed(int(seed))

    def act(self, obs: np.ndarray, env: DisasterSimEnv) -> np.ndarray:
        if not self._fits_checked:
            self._check_fits(obs, env)
        actions, _ = self.policy.act(obs[None], self.generator, greedy=self.greedy)
        return actions[0]

    def _check_fits(self, obs: np.ndarray, env: DisasterSimEnv) -> None:
        trained = (self.policy.obs_shape, self.policy.action_dims * self.policy.n_uvs)
        given = (tuple(obs.shape), tuple(int(n) for n in env.action_space.nvec))
        if given != trained:
            raise PolicyError(f"{self.source} was trained on observations {trained[0]} and actions {trained[1]}, "
                              f"but scene {env.scene.name!r} with these --param gives {given[0]} and {given[1]}: "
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
    return LearnedPolicy(ActorPolicy.from_checkpoint(document["learner"], device=resolved), greedy=greedy,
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
