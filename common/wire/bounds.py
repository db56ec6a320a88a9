"""What an honest actor's trajectory can hold, derived once from the scene, the sim parameters and the
algorithm, and checked on every trajectory the replay takes and every batch the learner takes.

The schema pins dtypes and shapes; these bounds pin magnitudes, which a schema cannot: one finite but
huge value (observations of 1e30, a reward of 1e20, a log-probability of -1e30) passes every finiteness
check and still makes the loss, then every parameter, NaN, or the return normaliser infinite.

======================  ===================================================================================
field                   bound and why
======================  ===================================================================================
``unroll_length``       T exactly: actors unroll ``AlgoConfig.unroll_length`` steps, no more, no fewer
``max_sequences``       B at most: what one actor steps (``envs_per_actor``, or one learner batch's worth)
``obs_channel_max``     the encoding's own :func:`~disastervc.common.sim.observation.channel_high`: channel 0
                        an obstacle cube with every UV's marker in it, channel 1 the fullest PoI cube with
                        every UV at full energy; every channel >= 0
``max_abs_reward``      eq 9's efficiency term is at most the scene's data over the cheapest slot that costs
                        energy (kappa <= 1, 1 - drop share <= 1); the penalty at most twice per UV (a refused
                        move and its depletion, in one slot); plus the actor's shaping term, if any
                        (|Phi| <= shaping_weight x the workzone's diagonal / l_max)
``min_behaviour_logp``  a component probability below float32's smallest normal cannot be drawn by the
                        actors' float32 inverse-CDF sampler, so the joint log-prob of U * 3 components is
                        above U * 3 * log(tiny)
weight version          in [0, the learner's current version] (the replay checks >= 0; the learner both)
``actors``              ``actor_id`` in [0, actors): the configured range (a label on the learner's metrics)
======================  ===================================================================================
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from disastervc.common.algos.batch import TrajectoryBatch
from disastervc.common.algos.config import AlgoConfig
from disastervc.common.cluster.config import ClusterConfig
from disastervc.common.sim import observation
from disastervc.common.sim.params import SimParams
from disastervc.common.sim.physics import move_table
from disastervc.common.sim.scene import Scene
from disastervc.common.training.run_spec import ResolvedRun
from disastervc.common.wire.protocol import ProtocolError
from disastervc.common.wire.schemas import DecodeLimits
from disastervc.common.wire.sockets import SocketConfig

SLACK = 1e-4
"""Added to every float bound: float32 sums of fractions round, and energy may go 1e-9 kJ below 0."""
ACTION_COMPONENTS_PER_UV = 3


def max_abs_reward(scene: Scene, params: SimParams) -> float:
    """The largest |r_t| eq 9 can give in ``scene`` under ``params`` (see the module docstring)."""
    _, lengths_m = move_table(params)
    flown_m = np.unique(np.concatenate([lengths_m, [0.0]]))  # 0: a refused move, or a hover
    cost_kj = params.beta1_kj_per_m * flown_m + params.beta2_kj_per_s * (params.tau_s - flown_m / params.speed_mps)
    paid_kj = cost_kj[cost_kj > 0]
    efficiency = float(scene.poi_data_mbit.sum()) / float(paid_kj.min()) if paid_kj.size else 0.0
    return efficiency + 2 * scene.n_uvs * params.penalty


def max_abs_shaping(scene: Scene, params: SimParams, algo: AlgoConfig) -> float:
    """The largest |F| = |gamma Phi(s') - Phi(s)| of ``AlgoConfig.shaping_weight``: no distance to data is
    longer than the workzone's diagonal."""
    diagonal_m = float(np.linalg.norm(scene.workzone_m))
    return (1.0 + algo.gamma) * algo.shaping_weight * diagonal_m / params.l_max_m


@dataclass(frozen=True)
class TrajectoryBounds:
    """Magnitude and size bounds of a TrajectoryBatch; :meth:`check` raises ProtocolError("range")."""

    unroll_length: int
    max_sequences: int
    obs_channel_max: tuple[float, ...]
    max_abs_reward: float
    min_behaviour_logp: float
    actors: int

    def __post_init__(self) -> None:
        for name in ("unroll_length", "max_sequences", "actors"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"TrajectoryBounds.{name} must be an integer >= 1, got {value!r}")
        for name in ("max_abs_reward", "min_behaviour_logp"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"TrajectoryBounds.{name} must be finite, got {getattr(self, name)!r}")

    @classmethod
    def for_run(cls, scene: Scene, params: SimParams, algo: AlgoConfig, max_sequences: int,
                actors: int) -> TrajectoryBounds:
        """The bounds of a run on ``scene`` with ``params`` (the scene's own merged with the run's)."""
        components = scene.n_uvs * ACTION_COMPONENTS_PER_UV
        return cls(unroll_length=algo.unroll_length, max_sequences=max_sequences,
                   obs_channel_max=observation.channel_high(scene),
                   max_abs_reward=max_abs_reward(scene, params) + max_abs_shaping(scene, params, algo),
                   min_behaviour_logp=components * float(np.log(np.finfo(np.float32).tiny)), actors=actors)

    def frame_bytes(self, obs_shape: tuple[int, ...]) -> int:
        """The largest frame of a trajectory or batch within the bounds: its observations, (T + 1) x B x
        obs float32; and at least a header's limit."""
        observations = (self.unroll_length + 1) * self.max_sequences * math.prod(obs_shape) * 4
        return max(observations, DecodeLimits().max_header_bytes)

    def decode_limits(self, obs_shape: tuple[int, ...], n_action_components: int) -> DecodeLimits:
        """Decode limits of a trajectory or batch within the bounds: every array at its largest, and a
        header at its own (the default's) limit."""
        T, B = self.unroll_length, self.max_sequences
        # actions int64, rewards and logp float32, dones bool per step; weight_version and uses int64
        small_arrays = T * B * (n_action_components * 8 + 4 + 4 + 1) + 2 * B * 8
        observations = (T + 1) * B * math.prod(obs_shape) * 4
        return DecodeLimits(max_message_bytes=observations + small_arrays + DecodeLimits().max_header_bytes)

    def check_shape(self, batch: TrajectoryBatch) -> None:
        """T and B; call before anything that costs time per transition."""
        if batch.unroll_length != self.unroll_length:
            raise ProtocolError("range", f"T = {batch.unroll_length} steps, the unroll length is {self.unroll_length}")
        if batch.n_sequences > self.max_sequences:
            raise ProtocolError("range", f"B = {batch.n_sequences} sequences > at most {self.max_sequences} "
                                         "(cluster.max_trajectory_sequences)")

    def check(self, batch: TrajectoryBatch, actor_id: object, max_weight_version: int | None = None) -> None:
        """Every bound of the module docstring; ``max_weight_version`` None: no upper bound (the replay
        does not know the learner's version)."""
        self.check_shape(batch)
        self.check_actor_id(actor_id)
        self._check_observations(batch.obs)
        reward_bound = self.max_abs_reward + SLACK
        if batch.rewards.size and float(np.abs(batch.rewards).max()) > reward_bound:
            raise ProtocolError("range", f"rewards reach {float(np.abs(batch.rewards).max()):.3g}, "
                                         f"|r| <= {reward_bound:.6g} in this scene")
        if batch.behaviour_logp.size and float(batch.behaviour_logp.min()) < self.min_behaviour_logp:
            raise ProtocolError("range", f"behaviour_logp reaches {float(batch.behaviour_logp.min()):.3g}, "
                                         f"below the floor {self.min_behaviour_logp:.6g}")
        versions = batch.weight_version
        if versions.size and int(versions.min()) < 0:
            raise ProtocolError("range", f"weight_version {int(versions.min())} < 0")
        if max_weight_version is not None and versions.size and int(versions.max()) > max_weight_version:
            raise ProtocolError("range", f"weight_version {int(versions.max())} > the newest published, "
                                         f"{max_weight_version}")

    def check_actor_id(self, actor_id: object) -> int:
        """``actor_id`` if it is an int in [0, actors) (it labels metrics: a bounded set)."""
        if isinstance(actor_id, bool) or not isinstance(actor_id, int) or not 0 <= actor_id < self.actors:
            raise ProtocolError("range", f"actor_id {actor_id!r:.40} is not in [0, {self.actors})")
        return actor_id

    def _check_observations(self, obs: np.ndarray) -> None:
        if not obs.size:
            return
        channels = obs.shape[2]
        if channels != len(self.obs_channel_max):
            raise ProtocolError("range", f"obs has {channels} channels, the encoding {len(self.obs_channel_max)}")
        per_channel = obs.reshape(obs.shape[0] * obs.shape[1], channels, -1)
        low, high = float(per_channel.min()), per_channel.max(axis=(0, 2))
        if low < -SLACK:
            raise ProtocolError("range", f"obs reaches {low:.3g}, every channel is >= 0")
        for channel, (value, bound) in enumerate(zip(high.tolist(), self.obs_channel_max, strict=True)):
            if value > bound + SLACK:
                raise ProtocolError("range", f"obs channel {channel} reaches {value:.3g}, at most {bound:.6g} "
                                             "in this scene")


def bounds_for_run(run: ResolvedRun, cluster: ClusterConfig) -> TrajectoryBounds:
    """The bounds of the run ``run`` on ``cluster``."""
    max_sequences = cluster.max_trajectory_sequences or run.envs_per_actor
    return TrajectoryBounds.for_run(run.scene, run.params, run.algo, max_sequences,
                                    max(cluster.actor_count(run.train.actors), 1))


def with_frame_cap(sockets: SocketConfig, frame_bytes: int | None) -> SocketConfig:
    """``sockets`` with MAXMSGSIZE lowered to ``frame_bytes`` (None: unchanged). libzmq applies it per
    frame, before buffering one; the frames of one multipart message it still assembles in full, so
    what a peer can make a receiver hold is this cap times the frames it sends (see README, security)."""
    if frame_bytes is None or 0 < sockets.max_message_bytes <= frame_bytes:
        return sockets
    return dataclasses.replace(sockets, max_message_bytes=frame_bytes)
