"""Test helpers for the wire: the tiny scene's trajectory arrays and a test's own ZeroMQ sockets."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import zmq

from disastervc.common.wire.sockets import SocketConfig, make_socket

TINY_OBS_SHAPE = (2, 5, 15, 15)
"""Observation of the tiny scene: 2 UVs, action dims (5, 8, 5), so 6 action components."""
TINY_ACTION_COMPONENTS = 6
TINY_UNROLL_LENGTH = 15
"""T of the default algorithm (drl-disastervc): a service of a tiny-scene run takes no other."""


def trajectory_arrays(reward: float = 0.0, steps: int = 2, sequences: int = 1) -> dict[str, np.ndarray]:
    """A valid ``trajectory`` message's arrays for the tiny scene; random observations seeded by
    ``reward``, so two rewards give two different payloads."""
    rng = np.random.default_rng(int(abs(reward) * 1000) % 2**32)
    return {"obs": rng.random((steps + 1, sequences, *TINY_OBS_SHAPE), dtype=np.float32),
            "actions": rng.integers(0, 5, (steps, sequences, TINY_ACTION_COMPONENTS)).astype(np.int64),
            "rewards": np.full((steps, sequences), reward, dtype=np.float32),
            "behaviour_logp": np.full((steps, sequences), -3.0, dtype=np.float32),
            "dones": np.zeros((steps, sequences), dtype=bool),
            "weight_version": np.ones(sequences, dtype=np.int64)}


class Sockets:
    """The test's own sockets, in a context of their own (as in another process), all closed at the end
    (pyzmq warns about sockets left to the garbage collector)."""

    def __init__(self) -> None:
        self.context = zmq.Context()
        self.opened: list[zmq.Socket] = []

    def make(self, zmq_type: int, config: SocketConfig | None = None, **endpoints: Any) -> zmq.Socket:
        sock = make_socket(self.context, zmq_type, config or SocketConfig(), **endpoints)
        self.opened.append(sock)
        return sock

    def close(self) -> None:
        for sock in self.opened:
            sock.close(linger=0)
        self.context.term()


def serve_a_learner(service: Any, router: zmq.Socket, answers: list[tuple[str, dict[str, np.ndarray], int]],
                    metrics: Any, updates: int) -> None:
    """Run ``service`` (a LearnerService whose batches endpoint is ``router``'s) in a thread, answer its
    batch requests with ``answers`` ((kind, arrays, batch_id), as a replay would), wait until it has made
    ``updates`` updates (60 s at most), then stop it and check that it stopped."""
    from disastervc.common.wire.protocol import encode
    from disastervc.common.wire.sockets import recv_message, send_message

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
            if metrics.registry.get_sample_value("dvc_learner_updates_total") == updates:
                break
            time.sleep(0.1)
    finally:
        stop.set()
        thread.join(timeout=60)
    assert not thread.is_alive()
