"""A training run resolved once: from the TrainConfig as given to the scene, typed settings and env spec.

``TrainConfig`` keeps what a person wrote (``algo_overrides`` over the preset, ``sim_params`` over the
scene's parameters) because that is what a run's config file records and what services are started with.
:class:`ResolvedRun` is built from it once per process, and everything after reads from it: the scene
loaded once, the typed :class:`~disastervc.common.algos.config.AlgoConfig` and
:class:`~disastervc.common.sim.params.SimParams`, and the :class:`~disastervc.common.sim.spec.EnvSpec`
that learner, replay and actors size their tensors and schemas by (Acme's builder: derive the specs once,
hand them down).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from disastervc.common.algos.config import AlgoConfig, make_algo_config
from disastervc.common.sim.batched import BatchedDisasterSim
from disastervc.common.sim.params import SimParams
from disastervc.common.sim.scene import Scene, load_scene
from disastervc.common.sim.spec import EnvSpec
from disastervc.common.training.config import TrainConfig


@dataclass(frozen=True)
class ResolvedRun:
    """One run's settings, typed: ``train`` as given, then what follows from it."""

    train: TrainConfig
    scene: Scene
    algo: AlgoConfig
    params: SimParams
    env: EnvSpec

    @classmethod
    def resolve(cls, train: TrainConfig, scene: Scene | None = None) -> ResolvedRun:
        """Load ``train.scene`` (unless given), apply the overrides, derive the env spec."""
        scene = scene if scene is not None else load_scene(train.scene)
        params = scene.sim_params(**train.sim_params)
        return cls(train=train, scene=scene, algo=make_algo_config(train.algo, **train.algo_overrides),
                   params=params, env=EnvSpec.of(scene, params))

    @property
    def envs_per_actor(self) -> int:
        """Envs each actor steps: ``train.envs_per_actor``, or one learner batch's worth of sequences."""
        return self.train.envs_per_actor or self.algo.sequences_per_batch

    def make_envs(self, n_envs: int, copy: bool = True) -> BatchedDisasterSim:
        """``n_envs`` envs of this run's scene and parameters, stepped together."""
        return BatchedDisasterSim(self.scene, n_envs=n_envs, copy=copy, **self.train.sim_params)

    def config_record(self) -> dict[str, Any]:
        """What config.json records: the run as given, the algorithm in full, the parameters resolved."""
        return {"train": self.train.to_dict(), "algo": self.algo.to_dict(), "sim": self.params.resolved_dict()}
