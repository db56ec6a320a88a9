"""Test helpers for the wire: the tiny scene's trajectory arrays and a test's own ZeroMQ sockets."""

from __future__ import annotations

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
