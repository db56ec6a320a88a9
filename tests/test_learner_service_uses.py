"""The learner service feeds the return normaliser once per batch: a batch's later uses (a batch_repeat
of one it holds, or the whole batch sent again with uses > 1) train but are not counted again."""

from __future__ import annotations

import numpy as np
import pytest
import zmq
from wire_helpers import serve_a_learner

from disastervc.common.algos.config import make_algo_config
from disastervc.common.algos.learner import Learner
from disastervc.common.algos.policy import ActorPolicy
from disastervc.common.cluster.config import ClusterConfig
from disastervc.common.sim.batched import BatchedDisasterSim
from disastervc.common.telemetry.metrics import MetricsRegistry
from disastervc.common.training.config import TrainConfig
from disastervc.common.training.rollout import RolloutWorker
from disastervc.common.training.run_spec import ResolvedRun
from disastervc.common.wire.sockets import bound_endpoint
from disastervc.services.coordinator.cluster import free_port
from disastervc.services.learner.service import LearnerService

SMALL = {"ego_channels": (4, 8), "fc_width": 32, "pc_channels": 8}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_only_a_batchs_first_use_feeds_the_return_normaliser(tmp_path, sockets):
    train = TrainConfig(scene="tiny", algo_overrides=SMALL, run_dir=str(tmp_path))
    algo = make_algo_config(train.algo, **SMALL)
    envs = BatchedDisasterSim("tiny", n_envs=algo.sequences_per_batch)
    policy = ActorPolicy(envs.obs_shape, envs.n_uvs, envs.action_dims, algo)
    policy.load_weights(*Learner(algo, envs.obs_shape, envs.n_uvs, envs.action_dims).publish_weights())
    batch, _, _ = RolloutWorker(envs, policy, algo.unroll_length, seed=0).collect()
    uses = [np.full(batch.n_sequences, n, dtype=np.int64) for n in (1, 2, 3)]
    answers = [("batch", {**batch.arrays(), "uses": uses[0]}, 7),  # first use, kept by the learner
               ("batch_repeat", {"uses": uses[1]}, 7),  # second use: the id only
               ("batch", {**batch.arrays(), "uses": uses[2]}, 8),  # third use sent whole
               ("batch", batch.arrays(), 9)]  # no uses: a fresh batch
    router = sockets.make(zmq.ROUTER, bind="tcp://127.0.0.1:*")
    cluster = ClusterConfig(batches=bound_endpoint(router), weights=f"tcp://127.0.0.1:{free_port()}",
                            trajectories=f"tcp://127.0.0.1:{free_port()}")
    metrics = MetricsRegistry("learner", process_metrics=False)
    service = LearnerService(ResolvedRun.resolve(train), cluster, metrics)
    serve_a_learner(service, router, answers, metrics, updates=len(answers))
    assert metrics.registry.get_sample_value("dvc_learner_updates_total") == len(answers)
    assert service.learner.return_scale.batches == 2  # the first use of batch 7, and batch 9
