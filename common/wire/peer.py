"""One service's end of the wire: what every service did by hand before, in one object.

A :class:`Peer` (after jupyter_client's ``Session``) owns, for one process:

- its identity, a sender name unique to this incarnation (:func:`~disastervc.common.wire.protocol.sender_id`),
  so a restarted process may count its sequence numbers from 1 again;
- its sequence numbers: every message it encodes carries the next one;
- decode with reject-and-count: a message that fails its schema, its signature or its bounds is
  counted under ``dvc_messages_rejected_total{reason}`` and logged (rate-limited), and the caller gets
  None instead of an exception, so one bad message never stops a service;
- duplicate rejection: per sender, sequence numbers must strictly increase
  (:class:`~disastervc.common.wire.protocol.SequenceGuard`), so a replayed or duplicated message is refused
  with reason ``duplicate``;
- the CURVE authenticator's lifetime for a service that binds server sockets: started before binding,
  stopped by :meth:`close` after those sockets are closed.

Checks a service makes after decoding (a batch's bounds, whether weights fit the policy) end in
:meth:`reject`, so every refusal is counted and logged the same way.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import zmq
from zmq.auth.thread import ThreadAuthenticator

from disastervc.common.telemetry import metrics as catalogue
from disastervc.common.telemetry.logging_setup import RateLimitedLogger
from disastervc.common.telemetry.metrics import MetricsRegistry
from disastervc.common.wire.protocol import Message, ProtocolError, SequenceGuard, Signer, decode, encode, sender_id
from disastervc.common.wire.schemas import MessageSchema
from disastervc.common.wire.security import CurveKeys, start_authenticator, stop_authenticator


class Peer:
    """The wire identity of one service process (``role``: ``learner``, ``replay``, ``actor3``...)."""

    def __init__(self, role: str, metrics: MetricsRegistry, log: logging.Logger, *,
                 context: zmq.Context | None = None, server_keys: CurveKeys | None = None) -> None:
        """``server_keys``: this process binds CURVE server sockets on ``context``; the authenticator that
        admits only the allowed client keys starts now, before any bind."""
        self.sender = sender_id(role)
        self.seq = 0
        self.guard = SequenceGuard()
        self.rejected = metrics.create(catalogue.MESSAGES_REJECTED)
        self.rejections = RateLimitedLogger(log, interval_s=10.0)
        self.authenticator: ThreadAuthenticator | None = None
        if server_keys is not None:
            if context is None:
                raise ValueError("a peer with server keys needs the context its server sockets use")
            self.authenticator = start_authenticator(context, server_keys)

    def encode(self, kind: str, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any],
               signer: Signer | None = None) -> list[Any]:
        """The frames of one message from this peer, numbered with its next sequence number."""
        self.seq += 1
        return encode(kind, arrays, meta, self.seq, self.sender, signer=signer)

    def decode(self, frames: Sequence[Any], expect: MessageSchema | Mapping[str, MessageSchema] | None,
               what: str, signer: Signer | None = None) -> Message | None:
        """The message, checked against ``expect`` (and ``signer``'s signature) and not a duplicate of one
        already taken from its sender; None when it was rejected (counted and logged as ``what``)."""
        try:
            return self.parse(frames, expect, signer)
        except ProtocolError as exc:
            self.reject(exc.reason, what, exc.detail)
            return None

    def parse(self, frames: Sequence[Any], expect: MessageSchema | Mapping[str, MessageSchema] | None,
              signer: Signer | None = None) -> Message:
        """:meth:`decode` for a caller that checks more before it counts a refusal once: raises
        ProtocolError (decode's, or "duplicate") and the caller ends in :meth:`reject`."""
        return self.guard.accept(decode(frames, expect, signer=signer))

    def reject(self, reason: str, what: str, detail: str) -> None:
        """Count a refused message under ``reason`` and log it (at most every 10 s per reason)."""
        self.rejected.labels(reason=reason).inc()
        self.rejections.warning(reason, "rejected %s (%s): %s", what, reason, detail)

    def close(self) -> None:
        """Stop the authenticator (after the server sockets it guards are closed: without it libzmq would
        admit any client key)."""
        stop_authenticator(self.authenticator)
        self.authenticator = None
