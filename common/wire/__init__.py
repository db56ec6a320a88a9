"""The wire: how DisasterVC processes talk over ZeroMQ.

* :mod:`.protocol` — the frame layout, ``encode`` / ``decode``, signing, duplicate rejection.
* :mod:`.schemas` — what each message kind may carry (array dtypes and shapes, meta, limits).
* :mod:`.sockets` — sockets with their reliability options, receive with timeout, heartbeats,
  reconnect backoff and the republish pattern for PUB/SUB late joiners.
* :mod:`.security` — CURVE keys, server / client socket setup, the ZAP allow-list, and when CURVE
  is required (any endpoint off loopback).

Nothing here opens a socket at import time.
"""
