"""Sockets and reliability patterns, over real ZeroMQ sockets on tcp loopback and inproc."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest
import zmq
from wire_helpers import Sockets

from disastervc.common.wire.protocol import Signer, decode, encode
from disastervc.common.wire.schemas import trajectory_schema, weights_schema
from disastervc.common.wire.sockets import (
    Heartbeat,
    RepublishTimer,
    SocketConfig,
    bound_endpoint,
    make_socket,
    recv_message,
    send_message,
)

pytestmark = pytest.mark.timeout(30)
FAST = SocketConfig(recv_timeout_ms=500, send_timeout_ms=500, heartbeat_interval_s=0.05)


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def trajectory(B: int = 2, T: int = 3) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(B)
    return {"obs": rng.random((T + 1, B, 2, 5, 15, 15), dtype=np.float32),
            "actions": rng.integers(0, 5, (T, B, 6)), "rewards": np.ones((T, B), np.float32),
            "behaviour_logp": np.full((T, B), -1.5, np.float32), "dones": np.zeros((T, B), bool),
            "weight_version": np.full(B, 4)}


def push_pull(sockets: Sockets, endpoint: str, config: SocketConfig = FAST) -> tuple[zmq.Socket, zmq.Socket]:
    pull = sockets.make(zmq.PULL, config, bind=endpoint)
    push = sockets.make(zmq.PUSH, config, connect=bound_endpoint(pull))
    return push, pull


# --- config and socket construction ----------------------------------------------------------------

@pytest.mark.parametrize("changes", [
    {"send_hwm": -1}, {"recv_hwm": 1.5}, {"linger_ms": True}, {"max_message_bytes": 0},
    {"recv_timeout_ms": -2}, {"heartbeat_interval_s": 0.0}, {"heartbeat_liveness": 0},
    {"reconnect_ivl_ms": 500, "reconnect_ivl_max_ms": 100},
])
def test_socket_config_rejects_bad_values(changes: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match="SocketConfig"):
        SocketConfig(**changes)


def test_make_socket_applies_every_option(sockets: Sockets) -> None:
    config = SocketConfig(send_hwm=7, recv_hwm=9, linger_ms=0, max_message_bytes=12345, recv_timeout_ms=321,
                          send_timeout_ms=654, reconnect_ivl_ms=50, reconnect_ivl_max_ms=800,
                          heartbeat_interval_s=0.5, heartbeat_liveness=4, zmtp_heartbeats=True)
    sock = sockets.make(zmq.SUB, config, connect="tcp://127.0.0.1:1")
    expected = {zmq.SNDHWM: 7, zmq.RCVHWM: 9, zmq.LINGER: 0, zmq.MAXMSGSIZE: 12345, zmq.RCVTIMEO: 321,
                zmq.SNDTIMEO: 654, zmq.RECONNECT_IVL: 50, zmq.RECONNECT_IVL_MAX: 800,
                zmq.HEARTBEAT_IVL: 500, zmq.HEARTBEAT_TIMEOUT: 2000}
    assert {option: sock.getsockopt(option) for option in expected} == expected
    # off by default (a libzmq 4.3.5 abort, see SocketConfig.zmtp_heartbeats), and off on request
    plain = sockets.make(zmq.SUB, SocketConfig(), connect="tcp://127.0.0.1:1")
    quiet = sockets.make(zmq.PULL, config, bind="tcp://127.0.0.1:*", zmtp_heartbeat=False)
    assert plain.getsockopt(zmq.HEARTBEAT_IVL) == 0 and quiet.getsockopt(zmq.HEARTBEAT_IVL) == 0


def test_make_socket_needs_an_endpoint_and_closes_the_socket_when_bind_fails(sockets: Sockets) -> None:
    with pytest.raises(ValueError, match="bind= or connect="):
        make_socket(sockets.context, zmq.PULL, FAST)
    with pytest.raises(ValueError, match="unsupported"):
        make_socket(sockets.context, 12345, FAST, bind="inproc://x")
    first = sockets.make(zmq.PULL, FAST, bind="tcp://127.0.0.1:*")
    assert bound_endpoint(first).startswith("tcp://127.0.0.1:")
    with pytest.raises(zmq.ZMQError):  # address in use: the half-made socket must be closed, not leaked
        make_socket(sockets.context, zmq.PULL, FAST, bind=bound_endpoint(first))


# --- messages over real sockets ------------------------------------------------------------------

@pytest.mark.parametrize("endpoint", ["tcp://127.0.0.1:*", "inproc://trajectories"])
def test_push_pull_round_trip_of_a_protocol_message(sockets: Sockets, endpoint: str) -> None:
    push, pull = push_pull(sockets, endpoint)
    signer = Signer(b"a-shared-key-of-at-least-16-bytes")
    arrays = trajectory()
    frames = encode("trajectory", arrays, {"actor_id": 1, "episodes": []}, 0, "actor-1", signer=signer)
    assert send_message(push, frames)
    received = recv_message(pull, timeout_ms=5000)
    assert received is not None and isinstance(received[0], zmq.Frame)  # zero-copy receive
    message = decode(received, trajectory_schema((2, 5, 15, 15), 6), signer=signer)
    for name, array in arrays.items():
        np.testing.assert_array_equal(message.arrays[name], array)
    copied = encode("trajectory", arrays, {"actor_id": 1, "episodes": []}, 1, "actor-1")
    assert send_message(push, copied, copy=True)
    received_bytes = recv_message(pull, timeout_ms=5000, copy=True)
    assert received_bytes is not None and decode(received_bytes).seq == 1


def test_recv_timeout_returns_none(sockets: Sockets) -> None:
    _, pull = push_pull(sockets, "tcp://127.0.0.1:*")
    start = time.monotonic()
    assert recv_message(pull, timeout_ms=200) is None
    elapsed_s = time.monotonic() - start
    assert 0.18 <= elapsed_s < 2.0
    assert recv_message(pull, timeout_ms=0) is None
    with pytest.raises(ValueError, match="timeout_ms"):
        recv_message(pull, timeout_ms=-1)


def fill_until_eagain(push: zmq.Socket, frames: list[Any], most: int) -> int:
    for count in range(most):
        if not send_message(push, frames, zmq.NOBLOCK):
            return count
    return most


def test_high_water_marks_bound_the_queue_inproc(sockets: Sockets) -> None:
    config = SocketConfig(send_hwm=2, recv_hwm=3, send_timeout_ms=100)
    push, pull = push_pull(sockets, "inproc://bounded", config)
    frames = encode("batch_request", {}, {}, 0, "p")
    queued = fill_until_eagain(push, frames, most=1000)
    assert 1 <= queued <= 2 + 3  # inproc pipes hold sndhwm + rcvhwm messages
    start = time.monotonic()
    assert not send_message(push, frames)  # a blocking send gives up after SNDTIMEO
    assert 0.08 <= time.monotonic() - start < 2.0
    drained = 0
    while recv_message(pull, timeout_ms=100) is not None:
        drained += 1
    assert drained == queued  # nothing was dropped: PUSH blocks, it does not discard
    assert send_message(push, frames, zmq.NOBLOCK)  # draining made room again


def test_high_water_marks_bound_memory_over_tcp(sockets: Sockets) -> None:
    """A receiver that never reads stalls a 1 MB-per-message sender after HWMs plus kernel buffers."""
    config = SocketConfig(send_hwm=2, recv_hwm=2)
    push, pull = push_pull(sockets, "tcp://127.0.0.1:*", config)
    assert send_message(push, encode("batch_request", {}, {}, 0, "p"))
    assert recv_message(pull, timeout_ms=5000) is not None  # the connection is up
    frames = encode("weights", {"blob": np.ones(2**18, np.float32)}, {}, 1, "p")
    queued = 0
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and queued < 500:
        if send_message(push, frames, zmq.NOBLOCK):
            queued += 1
        else:
            time.sleep(0.05)  # give the IO threads time to move what they can, then insist
            if not send_message(push, frames, zmq.NOBLOCK):
                break
            queued += 1
    assert 4 <= queued < 100, f"{queued} MB queued for a reader that never reads"


def test_sub_late_joiner_gets_the_republished_weights(sockets: Sockets) -> None:
    pub = sockets.make(zmq.PUB, FAST, bind="tcp://127.0.0.1:*")
    timer = RepublishTimer(interval_s=0.05)
    seq = 0
    state = {"policy.weight": np.full((4, 3), 0.5, np.float32)}
    latest = (1, state)
    send_message(pub, encode("weights", state, {"version": 1}, seq, "learner"))  # nobody hears this
    timer.mark()
    sub = sockets.make(zmq.SUB, FAST, connect=bound_endpoint(pub))
    assert recv_message(sub, timeout_ms=200) is None  # the slow joiner missed version 1
    received = None
    deadline = time.monotonic() + 5
    while received is None and time.monotonic() < deadline:
        if timer.due():
            seq += 1
            send_message(pub, encode("weights", latest[1], {"version": latest[0]}, seq, "learner"))
            timer.mark()
        received = recv_message(sub, timeout_ms=20)
    assert received is not None
    message = decode(received, weights_schema())
    assert message.meta["version"] == 1 and message.seq >= 1
    np.testing.assert_array_equal(message.arrays["policy.weight"], state["policy.weight"])


def test_linger_zero_closes_without_hanging_on_a_dead_peer() -> None:
    context = zmq.Context()
    probe = context.socket(zmq.PULL)
    free_port = probe.bind_to_random_port("tcp://127.0.0.1")
    probe.close(linger=0)  # nobody listens on free_port any more
    push = make_socket(context, zmq.PUSH, SocketConfig(linger_ms=0), connect=f"tcp://127.0.0.1:{free_port}")
    assert send_message(push, encode("batch_request", {}, {}, 0, "p"), zmq.NOBLOCK)  # queued, never deliverable
    push.close()
    terminated = threading.Event()

    def terminate() -> None:
        context.term()
        terminated.set()

    thread = threading.Thread(target=terminate, daemon=True)
    start = time.monotonic()
    thread.start()
    thread.join(timeout=5)
    assert terminated.is_set(), "context.term() hung on an unsent message"
    assert time.monotonic() - start < 1.0


def test_heartbeat_over_real_sockets_declares_a_silent_peer_dead(sockets: Sockets) -> None:
    push, pull = push_pull(sockets, "tcp://127.0.0.1:*")
    heartbeat = Heartbeat.from_config(FAST)  # 50 ms interval, liveness 3
    for seq in range(3):
        send_message(push, encode("batch_request", {}, {}, seq, "peer"))
    heard = 0
    start = time.monotonic()
    while not heartbeat.expired() and time.monotonic() - start < 5:
        if recv_message(pull, timeout_ms=int(heartbeat.interval_s * 1000)) is not None:
            heard += 1
            heartbeat.beat()
            silent_since = time.monotonic()
    assert heard == 3 and heartbeat.expired()
    assert 0.15 <= time.monotonic() - silent_since < 1.0


# --- pattern helpers with a fake clock -----------------------------------------------------------

def test_heartbeat_liveness_counts_down_per_missed_interval() -> None:
    clock = FakeClock()
    heartbeat = Heartbeat(interval_s=1.0, liveness=3, clock=clock)
    assert heartbeat.liveness == 3 and not heartbeat.expired() and heartbeat.send_due()
    heartbeat.sent()
    assert not heartbeat.send_due()
    clock.now += 1.5
    assert heartbeat.liveness == 2 and heartbeat.send_due()
    clock.now += 1.0
    assert heartbeat.liveness == 1 and not heartbeat.expired()
    heartbeat.beat()
    assert heartbeat.liveness == 3
    clock.now += 3.0
    assert heartbeat.liveness == 0 and heartbeat.expired()
    with pytest.raises(ValueError):
        Heartbeat(interval_s=0, liveness=3)


def test_republish_timer_is_due_after_its_interval() -> None:
    clock = FakeClock()
    timer = RepublishTimer(2.0, clock=clock)
    assert timer.due()
    timer.mark()
    clock.now += 1.9
    assert not timer.due()
    clock.now += 0.1
    assert timer.due()
