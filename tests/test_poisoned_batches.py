"""Poisoned batches: finite but huge values, and sizes no actor sends. Honest rollouts of the tiny
scene fall within TrajectoryBounds; each poison is rejected by name; a poison that still reaches the
Learner skips its update instead of making every parameter NaN; the return normaliser never takes a
non-finite value, from a batch or from a checkpoint."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
import zmq
from wire_helpers import serve_a_learner

from disastervc.common.algos.batch import TrajectoryBatch
from disastervc.common.algos.config import make_algo_config
from disastervc.common.algos.learner import Learner
from disastervc.common.algos.normalization import ReturnScale
from disastervc.common.algos.policy import ActorPolicy
from disastervc.common.cluster.config import ClusterConfig
from disastervc.common.sim import observation
from disastervc.common.sim.batched import BatchedDisasterSim
from disastervc.common.sim.scene import load_scene
from disastervc.common.telemetry.metrics import MetricsRegistry
from disastervc.common.training.config import TrainConfig
from disastervc.common.training.rollout import RolloutWorker
from disastervc.common.training.run_spec import ResolvedRun
from disastervc.common.wire.bounds import TrajectoryBounds, bounds_for_run, max_abs_reward
from disastervc.common.wire.protocol import ProtocolError
from disastervc.common.wire.sockets import bound_endpoint
from disastervc.services.coordinator.cluster import free_port
from disastervc.services.learner.service import LearnerService

pytestmark = pytest.mark.usefixtures("one_torch_thread")
SMALL = {"conv_channels": (8, 16), "fc_width": 32, "pc_channels": 8}


@pytest.fixture(scope="module")
def run():
    """The tiny scene's bounds, a learner and one honest batch rolled out by an actor's policy."""
    train = TrainConfig(scene="tiny", algo_overrides=SMALL)
    bounds = bounds_for_run(ResolvedRun.resolve(train), ClusterConfig())
    algo = make_algo_config(train.algo, **train.algo_overrides)
    envs = BatchedDisasterSim(load_scene("tiny"), n_envs=bounds.max_sequences)
    policy = ActorPolicy(envs.obs_shape, envs.n_uvs, envs.action_dims, algo)
    learner = Learner(algo, envs.obs_shape, envs.n_uvs, envs.action_dims)
    policy.load_weights(*learner.publish_weights())
    batch, _, _ = RolloutWorker(envs, policy, algo.unroll_length, seed=0).collect()
    return bounds, learner, batch


def poisoned(batch: TrajectoryBatch, **arrays: np.ndarray) -> TrajectoryBatch:
    return dataclasses.replace(batch, **arrays)


def test_bounds_follow_the_scene_and_the_algorithm():
    scene = load_scene("tiny")
    bounds = bounds_for_run(ResolvedRun.resolve(TrainConfig(scene="tiny")), ClusterConfig())
    assert bounds.unroll_length == make_algo_config("drl-disastervc").unroll_length
    assert bounds.max_sequences == make_algo_config("drl-disastervc").sequences_per_batch
    assert bounds.obs_channel_max == observation.channel_high(scene)
    assert bounds.actors == TrainConfig().actors
    wider = bounds_for_run(ResolvedRun.resolve(TrainConfig(scene="tiny", envs_per_actor=3, actors=5)),
                           ClusterConfig(max_trajectory_sequences=32))
    assert (wider.max_sequences, wider.actors) == (32, 5)
    # a penalty widens |r| by two events per UV; more data in the scene widens it too
    params = scene.sim_params()
    assert max_abs_reward(scene, params.replace(penalty=1.0)) == max_abs_reward(scene, params) + 2 * scene.n_uvs
    shaped = bounds_for_run(ResolvedRun.resolve(TrainConfig(scene="tiny", algo_overrides={"shaping_weight": 0.5})),
                            ClusterConfig())
    assert shaped.max_abs_reward == pytest.approx(bounds.max_abs_reward + 1.99 * 0.5 * float(np.linalg.norm(
        scene.workzone_m)) / params.l_max_m)


def test_honest_episodes_stay_within_the_bounds():
    """A whole episode of random moves in every env: observations and rewards within the bounds."""
    scene = load_scene("tiny")
    penalised = ResolvedRun.resolve(TrainConfig(scene="tiny", sim_params={"penalty": 1.0}))
    bounds = bounds_for_run(penalised, ClusterConfig())
    envs = BatchedDisasterSim(scene, n_envs=4, penalty=1.0)
    highest, rewards = envs.reset(seed=3).max(axis=(0, 2, 3, 4)), []
    rng = np.random.default_rng(3)
    for _ in range(envs.params.T):
        obs, reward, _, _, _ = envs.step(rng.integers(0, envs.action_dims, (4, envs.n_uvs, 3)).reshape(4, -1))
        highest = np.maximum(highest, obs.max(axis=(0, 2, 3, 4)))
        rewards.append(float(np.abs(reward).max()))
    assert np.all(highest <= np.array(bounds.obs_channel_max))
    assert max(rewards) <= bounds.max_abs_reward


def test_an_honest_batch_passes(run):
    bounds, learner, batch = run
    bounds.check(batch, 0, learner.weight_version)


def test_an_honest_batch_with_the_actors_shaping_passes():
    train = TrainConfig(scene="tiny", algo_overrides={**SMALL, "shaping_weight": 5.0})
    bounds = bounds_for_run(ResolvedRun.resolve(train), ClusterConfig())
    algo = make_algo_config(train.algo, **train.algo_overrides)
    envs = BatchedDisasterSim(load_scene("tiny"), n_envs=bounds.max_sequences)
    policy = ActorPolicy(envs.obs_shape, envs.n_uvs, envs.action_dims, algo)
    worker = RolloutWorker(envs, policy, algo.unroll_length, seed=1)
    for _ in range(4):  # 60 slots: a whole tiny episode, its end included
        batch, _, _ = worker.collect()
        bounds.check(batch, 0, policy.version)


@pytest.mark.parametrize("poison, message", [
    (lambda b: {"obs": np.full_like(b.obs, 1e30)}, "obs channel 0 reaches 1e\\+30"),
    (lambda b: {"obs": np.full_like(b.obs, -1.0)}, "obs reaches -1"),
    (lambda b: {"rewards": np.full_like(b.rewards, 1e20)}, "rewards reach 1e\\+20"),
    (lambda b: {"behaviour_logp": np.full_like(b.behaviour_logp, -1e30)}, "behaviour_logp reaches -1e\\+30"),
    (lambda b: {"weight_version": np.full_like(b.weight_version, -2**62)}, "weight_version -4611686018427387904 < 0"),
    (lambda b: {"weight_version": b.weight_version + 1}, "weight_version 2 > the newest published, 1"),
])
def test_each_poison_is_rejected_by_name(run, poison, message):
    bounds, learner, batch = run
    with pytest.raises(ProtocolError, match=message) as caught:
        bounds.check(poisoned(batch, **poison(batch)), 0, learner.weight_version)
    assert caught.value.reason == "range"


def test_t_is_the_unroll_length_b_is_bounded_and_actor_ids_are_in_range(run):
    bounds, _, batch = run
    longer = TrajectoryBatch.concat([batch, batch])  # 2 B
    with pytest.raises(ProtocolError, match=f"B = {2 * batch.n_sequences} sequences > at most {bounds.max_sequences}"):
        bounds.check_shape(longer)
    cut = poisoned(batch, obs=batch.obs[:-1], actions=batch.actions[:-1], rewards=batch.rewards[:-1],
                   behaviour_logp=batch.behaviour_logp[:-1], dones=batch.dones[:-1])
    with pytest.raises(ProtocolError, match=f"T = {bounds.unroll_length - 1} steps, the unroll length is"):
        bounds.check_shape(cut)
    for actor_id in (999, -7, bounds.actors, "0", True):
        with pytest.raises(ProtocolError, match="actor_id .* is not in"):
            bounds.check(batch, actor_id)
    assert bounds.check_actor_id(bounds.actors - 1) == bounds.actors - 1


def test_bounds_refuse_nonsense():
    with pytest.raises(ValueError, match="unroll_length must be an integer >= 1"):
        TrajectoryBounds(0, 1, (1.0, 1.0), 1.0, -1.0, 1)
    with pytest.raises(ValueError, match="max_abs_reward must be finite"):
        TrajectoryBounds(1, 1, (1.0, 1.0), math.inf, -1.0, 1)
    with pytest.raises(ValueError, match="max_trajectory_sequences must be an integer >= 0"):
        ClusterConfig(max_trajectory_sequences=-1)


def test_a_nonfinite_update_is_skipped_and_the_parameters_are_kept(run):
    _, learner, batch = run
    learner = Learner.from_state_dict(learner.state_dict())
    before = [p.detach().clone() for p in learner.model.parameters()]
    updates = learner.updates
    stats = learner.update(poisoned(batch, obs=np.full_like(batch.obs, 1e30)))
    assert not math.isfinite(stats.total_loss) or not math.isfinite(stats.grad_norm)
    assert learner.skipped_updates == 1 and learner.updates == updates
    assert all(torch.equal(a, b) for a, b in zip(before, learner.model.parameters(), strict=True))
    stats = learner.update(batch)  # the next honest batch trains as if the poison never came
    assert math.isfinite(stats.total_loss) and math.isfinite(stats.grad_norm) and learner.updates == updates + 1
    assert all(bool(torch.isfinite(p).all()) for p in learner.model.parameters())


def test_the_return_normaliser_never_takes_a_nonfinite_value():
    scale = ReturnScale(decay=0.9, floor=1e-3)
    discounts = torch.full((4, 2), 0.99)
    scale.update(torch.ones(4, 2), discounts)
    kept = scale.state_dict()
    scale.update(torch.full((4, 2), 1e20), discounts)  # its squares overflow float32 to inf
    assert scale.state_dict() == kept and math.isfinite(scale.scale)
    restored = ReturnScale(decay=0.9, floor=1e-3)
    restored.load_state_dict({"mean_square": math.inf, "batches": 7})  # saved by an older learner
    assert restored.state_dict() == {"mean_square": 0.0, "batches": 0} and restored.scale == 1e-3


def test_a_running_learner_rejects_poisoned_batches_and_its_updates_stay_finite(run, tmp_path, sockets):
    """A LearnerService asking a stand-in replay (any local process can bind the batch port) gets each
    poison, then honest batches: the poisons are counted as "range", the honest ones train, and every
    parameter stays finite."""
    _, _, honest = run
    router = sockets.make(zmq.ROUTER, bind="tcp://127.0.0.1:*")
    cluster = ClusterConfig(batches=bound_endpoint(router), weights=f"tcp://127.0.0.1:{free_port()}",
                            trajectories=f"tcp://127.0.0.1:{free_port()}", learner_held_batches=0)
    train = TrainConfig(scene="tiny", algo_overrides=SMALL, run_dir=str(tmp_path))
    metrics = MetricsRegistry("learner", process_metrics=False)
    service = LearnerService(ResolvedRun.resolve(train), cluster, metrics)
    poisons = [{"obs": np.full_like(honest.obs, 1e30)}, {"rewards": np.full_like(honest.rewards, 1e20)},
               {"behaviour_logp": np.full_like(honest.behaviour_logp, -1e30)},
               {"weight_version": np.full_like(honest.weight_version, -2**62)}]
    answers = [{**honest.arrays(), **poison} for poison in poisons] + [honest.arrays()] * 2
    serve_a_learner(service, router, [("batch", arrays, seq) for seq, arrays in enumerate(answers, start=1)],
                    metrics, updates=2)
    assert metrics.registry.get_sample_value("dvc_messages_rejected_total", {"reason": "range"}) == len(poisons)
    assert metrics.registry.get_sample_value("dvc_learner_updates_total") == 2
    assert metrics.registry.get_sample_value("dvc_learner_updates_skipped_total") == 0
    assert all(bool(torch.isfinite(p).all()) for p in service.learner.model.parameters())
    assert math.isfinite(service.learner.return_scale.scale)
