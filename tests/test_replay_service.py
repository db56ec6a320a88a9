"""The replay service in a thread, over real loopback sockets: requests left behind by a learner that
reconnected, and batches whose actions lie outside the action space."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zmq

from disastervc.common.algos.batch import TrajectoryBatch
from disastervc.common.cluster.config import ClusterConfig
from disastervc.common.telemetry.metrics import MetricsRegistry
from disastervc.common.wire.protocol import decode, encode
from disastervc.common.wire.sockets import recv_message
from disastervc.services.coordinator.cluster import free_port
from disastervc.services.replay.service import ReplayService

OBS_SHAPE = (2, 5, 15, 15)
ACTION_DIMS = (5, 8, 5)


def batch(action_value: int = 1) -> TrajectoryBatch:
    steps, sequences = 3, 2
    return TrajectoryBatch(obs=np.zeros((steps + 1, sequences, *OBS_SHAPE), np.float32),
                           actions=np.full((steps, sequences, 6), action_value, np.int64),
                           rewards=np.zeros((steps, sequences), np.float32),
                           behaviour_logp=np.full((steps, sequences), -1.0, np.float32),
                           dones=np.zeros((steps, sequences), bool), weight_version=np.ones(sequences, np.int64))


@pytest.fixture
def replay():
    cluster = ClusterConfig(trajectories=f"tcp://127.0.0.1:{free_port()}", batches=f"tcp://127.0.0.1:{free_port()}")
    service = ReplayService(cluster, capacity=4, max_uses=2, obs_shape=OBS_SHAPE, n_action_components=6,
                            metrics=MetricsRegistry("replay", process_metrics=False), action_dims=ACTION_DIMS)
    stop = threading.Event()
    thread = threading.Thread(target=service.run, args=(stop,), daemon=True)
    thread.start()
    context = zmq.Context()
    yield cluster, service, context
    stop.set()
    thread.join(timeout=10)
    context.destroy(linger=0)


def push(context: zmq.Context, cluster: ClusterConfig, item: TrajectoryBatch, seq: int) -> None:
    sock = context.socket(zmq.PUSH)
    sock.connect(cluster.trajectories)
    sock.send_multipart(encode("trajectory", item.arrays(), {"actor_id": 0, "episodes": []}, seq, "test-actor"))
    time.sleep(0.3)
    sock.close(linger=1000)


def request(context: zmq.Context, cluster: ClusterConfig, seq: int) -> zmq.Socket:
    dealer = context.socket(zmq.DEALER)
    dealer.connect(cluster.batches)
    dealer.send_multipart(encode("batch_request", {}, {"batch_size": 6}, seq, f"test-learner-{seq}"))
    return dealer


def wait_until(predicate, seconds: float = 5.0) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def test_a_batch_goes_to_a_live_learner_not_to_a_vanished_one(replay):
    cluster, service, context = replay
    gone = request(context, cluster, 1)
    assert wait_until(lambda: len(service.waiting) == 1)
    gone.close(linger=0)  # the learner reconnected: its request stays queued in the replay
    time.sleep(0.3)
    live = request(context, cluster, 2)
    assert wait_until(lambda: len(service.waiting) == 2)
    push(context, cluster, batch(), seq=1)
    frames = recv_message(live, 5000)
    assert frames is not None, "the live learner got nothing"
    message = decode(frames)
    assert message.kind == "batch" and message.arrays["uses"].tolist() == [1, 1]
    assert service.m_stale._value.get() == 1
    live.close(linger=0)


def test_actions_outside_the_action_space_are_rejected_and_not_stored(replay):
    cluster, service, context = replay
    push(context, cluster, batch(action_value=9), seq=1)  # 9 >= n_polar = 5
    assert wait_until(lambda: service.m_rejected.labels(reason="invalid")._value.get() == 1)
    assert service.replay.occupancy == 0
    push(context, cluster, batch(action_value=4), seq=2)
    assert wait_until(lambda: service.replay.occupancy == 1)
