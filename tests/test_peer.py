"""The wire peer every service uses: numbering, reject-and-count, duplicate rejection, authenticator."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pytest
import zmq

from disastervc.common.telemetry.metrics import MetricsRegistry
from disastervc.common.wire.peer import Peer
from disastervc.common.wire.protocol import Signer
from disastervc.common.wire.schemas import weights_schema
from disastervc.common.wire.security import CurveKeys, generate_keys

log = logging.getLogger("test_peer")


def rejected(metrics: MetricsRegistry, reason: str) -> float:
    return metrics.registry.get_sample_value("dvc_messages_rejected_total", {"reason": reason}) or 0.0


def test_a_peer_numbers_its_messages_and_refuses_a_repeated_one() -> None:
    sender, receiver = (Peer(role, MetricsRegistry(role, process_metrics=False), log)
                        for role in ("learner", "actor0"))
    first = sender.encode("weights", {"w": np.ones(3, np.float32)}, {"version": 1})
    second = sender.encode("weights", {"w": np.ones(3, np.float32)}, {"version": 2})
    taken = receiver.decode(first, weights_schema(), "weights")
    assert taken is not None and (taken.seq, taken.sender) == (1, sender.sender)
    assert sender.sender.startswith("learner/")
    assert receiver.decode(second, weights_schema(), "weights").seq == 2  # type: ignore[union-attr]
    metrics = MetricsRegistry("actor1", process_metrics=False)
    other = Peer("actor1", metrics, log)
    assert other.decode(second, weights_schema(), "weights") is not None
    assert other.decode(first, weights_schema(), "weights") is None  # older than one already taken
    assert other.decode(second, weights_schema(), "weights") is None  # the same one again
    assert rejected(metrics, "duplicate") == 2
    # a restarted sender is a new sender name: it may count from 1 again
    restarted = Peer("learner", MetricsRegistry("l2", process_metrics=False), log)
    assert other.decode(restarted.encode("weights", {}, {"version": 1}), weights_schema(), "weights") is not None


def test_a_bad_message_is_counted_by_reason_and_never_raises(caplog: pytest.LogCaptureFixture) -> None:
    metrics = MetricsRegistry("actor0", process_metrics=False)
    receiver = Peer("actor0", metrics, log)
    key = Signer(os.urandom(32))
    sender = Peer("learner", MetricsRegistry("learner", process_metrics=False), log)
    unsigned = sender.encode("weights", {}, {"version": 3})
    forged = sender.encode("weights", {}, {"version": 4}, signer=Signer(os.urandom(32)))
    signed = sender.encode("weights", {}, {"version": 5}, signer=key)
    with caplog.at_level(logging.WARNING, logger="test_peer"):
        assert receiver.decode([b"\x93garbage"], weights_schema(), "weights") is None
        assert receiver.decode(unsigned, weights_schema(), "weights", signer=key) is None
        assert receiver.decode(forged, weights_schema(), "weights", signer=key) is None
    assert receiver.decode(signed, weights_schema(), "weights", signer=key).meta["version"] == 5  # type: ignore[union-attr]
    assert rejected(metrics, "header") + rejected(metrics, "truncated") == 1
    assert rejected(metrics, "signature") == 2
    assert "rejected weights (signature)" in caplog.text
    receiver.reject("invalid", "weights", "they do not fit the policy")
    assert rejected(metrics, "invalid") == 1


def test_a_server_peer_runs_the_authenticator_until_closed(tmp_path: Path) -> None:
    generate_keys(tmp_path / "keys")
    keys = CurveKeys.load(tmp_path / "keys", server=True)
    context = zmq.Context()
    try:
        peer = Peer("replay", MetricsRegistry("replay", process_metrics=False), log, context=context,
                    server_keys=keys)
        assert peer.authenticator is not None and peer.authenticator.is_alive()
        authenticator = peer.authenticator
        peer.close()
        assert peer.authenticator is None and not authenticator.is_alive()
        with pytest.raises(ValueError, match="needs the context"):
            Peer("replay", MetricsRegistry("r2", process_metrics=False), log, server_keys=keys)
    finally:
        context.term()
