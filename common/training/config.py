"""The training run's own settings (what to train, where, for how long), beside AlgoConfig (how)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from disastervc.common.algos.config import ALGO_NAMES


@dataclass(frozen=True)
class TrainConfig:
    """One training run. ``algo_overrides`` go to ``make_algo_config``; ``sim_params`` to the env."""

    algo: str = "drl-disastervc"
    """One of ``ALGO_NAMES``."""
    scene: str = "city-earthquake"
    """A bundled scene name or a scene file path."""
    total_env_steps: int = 200_000
    """Stop once the actors have taken this many env steps (all envs together)."""
    run_dir: str = "runs/train"
    """Where config, checkpoints/, tb/, logs/ and summary.json go."""
    seed: int = 0
    device: str = "cpu"
    """torch device of the learner: ``cpu``, ``cuda`` or ``cuda:N``. Actors always act on the CPU."""
    actors: int = 2
    """Actors (rollout workers); each steps ``envs_per_actor`` envs."""
    envs_per_actor: int = 0
    """Envs per actor; 0 means one learner batch's worth of sequences (batch_size // unroll_length)."""
    checkpoint_every_updates: int = 200
    """Write a checkpoint every this many learner updates (and always at the end)."""
    eval_episodes: int = 3
    """Evaluation episodes at the end (actions sampled with a fixed seed); their mean metrics go into
    summary.json. 0 skips it."""
    resume: bool = False
    """Continue from the newest checkpoint in run_dir/checkpoints (counters, weights, optimizer)."""
    algo_overrides: dict[str, Any] = field(default_factory=dict)
    sim_params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.algo not in ALGO_NAMES:
            raise ValueError(f"algo must be one of {', '.join(ALGO_NAMES)}, got {self.algo!r}")
        for name in ("total_env_steps", "actors", "checkpoint_every_updates"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        for name in ("envs_per_actor", "eval_episodes", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
        if not (self.device == "cpu" or self.device == "cuda" or self.device.startswith("cuda:")):
            raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {self.device!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
