"""The learner service feeds the return normaliser once per batch: a batch's later uses (a batch_repeat
of one it holds, or the whole batch sent again with uses > 1) train but are not counted again."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zmq

from disastervc.common.algos.config import make_algo_config
from disastervc.common.algos.learner import Learner
from disastervc.common.algos.policy import ActorPolicy
from disastervc.common.cluster.config import ClusterConfig
from disastervc.common.sim.batched import BatchedDisasterSim
from disastervc.common.telemetry.metrics import MetricsRegistry
from disastervc.common.training.config import TrainConfig
from disastervc.common.training.rollout import RolloutWorker
from disastervc.common.wire.protocol import encode
from disastervc.common.wire.sockets import bound_endpoint, recv_message, send_message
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
    service = LearnerService(train, cluster, metrics)
    stop = threading.Event()
    thread = threading.Thread(target=service.run, args=(stop,), daemon=True)
    thread.start()
    try:
        for seq, (kind, arrays, batch_id) in enumerate(answers, start=1):
            request = recv_message(router, 30_000)
            assert request is not None, "the learner asked for no batch"
            frames = encode(kind, arrays, {"actor_id": 0, "batch_id": batch_id}, seq, "replay/stand-in")
            assert send_message(router, [request[0], *frames])
        for _ in range(600):  # bounded: 60 s
            if metrics.registry.get_sample_value("dvc_learner_updates_total") == len(answers):
                break
            time.sleep(0.1)
    finally:
        stop.set()
        thread.join(timeout=60)
    assert not thread.is_alive()
    assert metrics.registry.get_sample_value("dvc_learner_updates_total") == len(answers)
    assert service.learner.return_scale.batches == 2  # the first use of batch 7, and batch 9
