"""The replay service in a thread, over real loopback sockets: requests left behind by a learner that
reconnected, batches whose actions lie outside the action space, and later uses sent as batch ids to
a learner that holds the batch (with the learner's store of them)."""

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
    assert wait_until(lambda: service.peer.rejected.labels(reason="invalid")._value.get() == 1)
    assert service.replay.occupancy == 0
    push(context, cluster, batch(action_value=4), seq=2)
    assert wait_until(lambda: service.replay.occupancy == 1)


def test_a_repeated_trajectory_message_is_refused_as_a_duplicate(replay):
    """The replay's wire peer: per sender, sequence numbers must rise, so a message sent again (a
    replay attack, or a duplicate) is counted and not stored twice."""
    cluster, service, context = replay
    push(context, cluster, batch(), seq=5)
    assert wait_until(lambda: service.replay.occupancy == 1)
    push(context, cluster, batch(), seq=5)
    push(context, cluster, batch(), seq=4)
    assert wait_until(lambda: service.peer.rejected.labels(reason="duplicate")._value.get() == 2)
    assert service.m_rejected_trajectories.labels(reason="duplicate")._value.get() == 2
    assert service.replay.occupancy == 1
    push(context, cluster, batch(), seq=6)
    assert wait_until(lambda: service.replay.occupancy == 2)


def ask(dealer: zmq.Socket, seq: int, held: object = None):
    meta = {"batch_size": 6} if held is None else {"batch_size": 6, "held": held}
    dealer.send_multipart(encode("batch_request", {}, meta, seq, "test-learner"))
    frames = recv_message(dealer, 5000)
    return None if frames is None else decode(frames)


def test_a_use_of_a_batch_the_learner_holds_goes_as_its_id_alone(replay):
    cluster, service, context = replay
    push(context, cluster, batch(), seq=1)
    assert wait_until(lambda: service.replay.occupancy == 1)
    dealer = context.socket(zmq.DEALER)
    dealer.connect(cluster.batches)
    first = ask(dealer, 1)
    assert first.kind == "batch" and first.arrays["uses"].tolist() == [1, 1] and "obs" in first.arrays
    batch_id = first.meta["batch_id"]
    second = ask(dealer, 2, held=[batch_id + 7, batch_id])
    assert second.kind == "batch_repeat" and second.meta["batch_id"] == batch_id
    assert set(second.arrays) == {"uses"} and second.arrays["uses"].tolist() == [2, 2]
    # b_K = 2 uses: retired, whichever way they went (counted just after the send, in the replay's thread)
    assert wait_until(lambda: service.replay.occupancy == 0 and service.m_served._value.get() == 2)
    assert service.m_repeats._value.get() == 1
    push(context, cluster, batch(), seq=2)
    third = ask(dealer, 3, held=[batch_id])  # a new batch: not held, so sent whole with a new id
    assert third.kind == "batch" and third.meta["batch_id"] == batch_id + 1
    dealer.close(linger=0)


@pytest.mark.parametrize("held", ["0", [True], [-1], [0.5], list(range(300))])
def test_a_request_with_a_malformed_held_list_is_rejected(replay, held):
    cluster, service, context = replay
    dealer = context.socket(zmq.DEALER)
    dealer.connect(cluster.batches)
    dealer.send_multipart(encode("batch_request", {}, {"batch_size": 6, "held": held}, 1, "test-learner"))
    assert wait_until(lambda: service.peer.rejected.labels(reason="meta")._value.get() == 1)
    assert not service.waiting
    push(context, cluster, batch(), seq=1)
    assert ask(dealer, 2, held=[]).kind == "batch"  # and it still answers a well-formed request
    dealer.close(linger=0)


def test_the_learner_keeps_the_most_recently_used_batches_of_the_current_replay():
    from disastervc.services.learner.batches import HeldBatches

    held = HeldBatches(capacity=2)
    first, second, third = batch(1), batch(2), batch(3)
    held.keep("replay-a", 0, first)
    held.keep("replay-a", 1, second)
    assert held.get("replay-a", 0) is first  # 0 is now the most recently used
    held.keep("replay-a", 2, third)  # evicts 1, the least recently used
    assert held.ids() == [0, 2] and held.get("replay-a", 1) is None
    assert held.get("replay-b", 0) is None  # a restarted replay's ids name other batches
    assert held.ids() == []  # so the next requests list none of the old ones
    off = HeldBatches(capacity=0)
    off.keep("replay-a", 0, first)
    assert off.ids() == [] and off.get("replay-a", 0) is None


@pytest.mark.parametrize("bad", [-1, 257, True, "8"])
def test_the_learners_store_is_bounded_by_what_a_request_may_list(bad):
    from disastervc.common.config.loader import ConfigError

    assert ClusterConfig.from_dict({"learner_held_batches": 256}).learner_held_batches == 256
    with pytest.raises(ConfigError, match="learner_held_batches"):
        ClusterConfig.from_dict({"learner_held_batches": bad})


def big_batch() -> TrajectoryBatch:
    """About 1.8 MB, so that a few fill the socket buffers of a peer that does not read."""
    steps, sequences = 50, 4
    return TrajectoryBatch(obs=np.zeros((steps + 1, sequences, *OBS_SHAPE), np.float32),
                           actions=np.ones((steps, sequences, 6), np.int64),
                           rewards=np.zeros((steps, sequences), np.float32),
                           behaviour_logp=np.full((steps, sequences), -1.0, np.float32),
                           dones=np.zeros((steps, sequences), bool), weight_version=np.ones(sequences, np.int64))


def test_a_flood_of_requests_from_one_connection_is_capped_and_a_learner_is_served_first(replay):
    cluster, service, context = replay
    flooder = context.socket(zmq.DEALER)
    flooder.connect(cluster.batches)
    flood = 1000
    for seq in range(1, flood + 1):
        flooder.send_multipart(encode("batch_request", {}, {"batch_size": 6}, seq, "flooder"))
    refused = flood - service.max_outstanding
    assert wait_until(lambda: service.peer.rejected.labels(reason="flood")._value.get() == refused, seconds=60)
    assert len(service.waiting) == service.max_outstanding == 2 * cluster.batch_prefetch
    learner = request(context, cluster, flood + 1)  # asks after the flooder's requests that were let in
    assert wait_until(lambda: len(service.waiting) == service.max_outstanding + 1)
    push(context, cluster, batch(), seq=1)
    frames = recv_message(learner, 10_000)
    assert frames is not None
    served = decode(frames)
    assert served.kind == "batch" and served.arrays["uses"].tolist() == [1, 1]  # the first use: the learner's
    assert wait_until(lambda: service.m_served._value.get() == 2)  # the second went to the flooder
    for sock in (flooder, learner):
        sock.close(linger=0)


def test_a_connection_that_asks_and_never_reads_is_dropped_instead_of_stalling_the_replay(replay):
    cluster, service, context = replay
    silent = context.socket(zmq.DEALER)
    silent.setsockopt(zmq.RCVHWM, 1)
    silent.connect(cluster.batches)
    pusher = context.socket(zmq.PUSH)
    pusher.connect(cluster.trajectories)
    full_pipe = service.m_dropped_requests.labels(reason="full_pipe")
    seq = 0
    for _ in range(200):  # ~2 MB more for it each round, until its pipe is full
        if full_pipe._value.get() >= 1:
            break
        for _ in range(2):
            seq += 1
            silent.send_multipart(encode("batch_request", {}, {"batch_size": 6}, seq, "silent"))
        seq += 1
        pusher.send_multipart(encode("trajectory", big_batch().arrays(), {"actor_id": 0, "episodes": []}, seq, "actor"))
        time.sleep(0.05)
    assert full_pipe._value.get() >= 1
    learner = request(context, cluster, seq + 1)  # the replay still serves a learner that reads
    push(context, cluster, batch(), seq=seq + 2)
    frames = recv_message(learner, 10_000)
    assert frames is not None and decode(frames).kind == "batch"
    for sock in (silent, pusher, learner):
        sock.close(linger=0)



def test_batches_that_arrive_while_the_run_stops_are_counted_as_in_flight_and_not_stored():
    cluster = ClusterConfig(trajectories=f"tcp://127.0.0.1:{free_port()}", batches=f"tcp://127.0.0.1:{free_port()}",
                            stop_flush_s=0.3)
    service = ReplayService(cluster, capacity=4, max_uses=2, obs_shape=OBS_SHAPE, n_action_components=6,
                            metrics=MetricsRegistry("replay", process_metrics=False), action_dims=ACTION_DIMS)
    stop, drain = threading.Event(), threading.Event()  # drain: SIGUSR1 from dvc-cluster up as the run stops
    thread = threading.Thread(target=service.run, args=(stop, drain), daemon=True)
    thread.start()
    context = zmq.Context()
    pusher = context.socket(zmq.PUSH)
    pusher.connect(cluster.trajectories)
    meta = {"actor_id": 0, "episodes": []}
    for seq in range(1, 7):  # 4 fill the RER (b_M = 4), 2 wait in the socket: the replay stops reading
        pusher.send_multipart(encode("trajectory", batch().arrays(), meta, seq, "actor"))
    assert wait_until(lambda: service.m_received._value.get() == 4)
    time.sleep(0.3)
    assert service.m_in_flight_at_stop._value.get() == 0  # while it runs, they wait (back-pressure)
    drain.set()  # the run stops: what the actors flush is taken in and counted
    assert wait_until(lambda: service.m_in_flight_at_stop._value.get() == 2)
    stop.set()
    pusher.send_multipart(encode("trajectory", batch().arrays(), meta, 7, "actor"))  # flushed as the actor stops
    pusher.send_multipart(encode("trajectory", batch().arrays(), meta, 8, "actor")[:-1])  # truncated: rejected
    thread.join(timeout=10)
    assert not thread.is_alive()
    assert service.m_in_flight_at_stop._value.get() == 3
    assert service.m_rejected_trajectories.labels(reason="truncated")._value.get() == 1
    assert service.m_received._value.get() == 4 and service.replay.occupancy == 4
    pusher.close(linger=0)
    context.destroy(linger=0)
