"""ZeroMQ sockets with every reliability option set from one config, and the zguide's patterns.

* :func:`make_socket` applies LINGER (0: closing never waits for unsent messages, so a process with
  a dead peer still exits), SNDHWM / RCVHWM (bounded queues: a slow receiver makes a PUSH sender
  block or get EAGAIN, and makes PUB drop, instead of growing memory), MAXMSGSIZE (libzmq drops a
  peer that sends a larger frame, before buffering it), RCVTIMEO / SNDTIMEO, RECONNECT_IVL and
  RECONNECT_IVL_MAX (exponential reconnect backoff), and ZMTP heartbeats on TCP.
* :func:`recv_message` polls with a timeout: no receive in DisasterVC blocks forever.
* :class:`Heartbeat` is the Paranoid Pirate liveness count: a peer is dead after
  ``heartbeat_liveness`` intervals without hearing from it (libzmq's RECONNECT_IVL / RECONNECT_IVL_MAX
  space the reconnects).
* PUB/SUB has the *slow joiner* problem: a subscriber only receives what is published after its
  connection and subscription reach the publisher, so a late joiner (or a restarted actor) would
  never get the weights published before it. Pattern: the publisher keeps its latest (version, state)
  and re-sends it whenever :class:`RepublishTimer` is due; subscribers drop versions they already
  hold. Re-encode on each republish so ``seq`` keeps increasing (a peer's SequenceGuard refuses a
  repeated one)::

      latest = (version, state)                       # on every new version: publish now
      ...
      if timer.due():                                 # in the publisher's loop
          send_message(pub, peer.encode("weights", latest[1], {"version": latest[0]}))
          timer.mark()
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import zmq

from disastervc.common.wire.security import CurveKeys, apply_client, apply_server

Clock = Callable[[], float]

_SUPPORTED_TYPES = {zmq.PUSH, zmq.PULL, zmq.PUB, zmq.SUB, zmq.REQ, zmq.REP, zmq.DEALER, zmq.ROUTER,
                    zmq.PAIR, zmq.XPUB, zmq.XSUB}


@dataclass(frozen=True)
class SocketConfig:
    """Options for one socket; services expose these in their own config files."""

    send_hwm: int = 4
    """Messages queued for sending per peer before PUSH blocks / PUB drops (a trajectory is ~32 MB)."""
    recv_hwm: int = 4
    """Messages queued on the receiving side per peer."""
    linger_ms: int = 0
    """How long close() waits to flush unsent messages; 0 so shutdown never hangs on a dead peer."""
    max_message_bytes: int = 256 * 2**20
    """ZMQ_MAXMSGSIZE: libzmq disconnects a peer sending a larger frame; -1 means no limit."""
    recv_timeout_ms: int = 1000
    """RCVTIMEO for plain recv() calls and the default poll timeout of services."""
    send_timeout_ms: int = 1000
    """SNDTIMEO: a blocking send that cannot queue gives up (EAGAIN) after this long."""
    heartbeat_interval_s: float = 1.0
    """Interval between heartbeats (application and ZMTP)."""
    heartbeat_liveness: int = 3
    """Missed heartbeat intervals before a peer counts as dead (Paranoid Pirate)."""
    zmtp_heartbeats: bool = False
    """libzmq's own PING/PONG on TCP (HEARTBEAT_IVL/TIMEOUT from the two fields above). Off by default:
    libzmq 4.3.5 can abort the process (``Assertion failed: !_io_error (src/stream_engine_base.cpp)``)
    when a heartbeat timer fires on a connection whose peer just went away, which is exactly what a
    restarted learner or replay does. Liveness is covered in the application instead: the learner
    re-publishes weights every ``republish_interval_s`` and re-opens its batch socket (Lazy Pirate)
    after ``heartbeat_liveness`` silent intervals."""
    reconnect_ivl_ms: int = 100
    """First reconnect delay after a connection drops."""
    reconnect_ivl_max_ms: int = 5000
    """Reconnect delays double up to this (ZMQ_RECONNECT_IVL_MAX)."""

    def __post_init__(self) -> None:
        for name in ("send_hwm", "recv_hwm", "linger_ms", "reconnect_ivl_ms"):
            if _is_bad_int(getattr(self, name), minimum=0):
                raise ValueError(f"SocketConfig.{name} must be an int >= 0, got {getattr(self, name)!r}")
        for name in ("max_message_bytes", "recv_timeout_ms", "send_timeout_ms"):
            if _is_bad_int(getattr(self, name), minimum=-1) or getattr(self, name) == 0:
                raise ValueError(f"SocketConfig.{name} must be a positive int or -1, "
                                 f"got {getattr(self, name)!r}")
        if _is_bad_int(self.heartbeat_liveness, minimum=1):
            raise ValueError("SocketConfig.heartbeat_liveness must be an int >= 1, "
                             f"got {self.heartbeat_liveness!r}")
        if not self.heartbeat_interval_s > 0:
            raise ValueError("SocketConfig.heartbeat_interval_s must be > 0, "
                             f"got {self.heartbeat_interval_s!r}")
        if _is_bad_int(self.reconnect_ivl_max_ms, minimum=0) or (
                0 < self.reconnect_ivl_max_ms < self.reconnect_ivl_ms):
            raise ValueError("SocketConfig.reconnect_ivl_max_ms must be 0 (no backoff) or at least "
                             f"reconnect_ivl_ms, got {self.reconnect_ivl_max_ms!r}")


def _is_bad_int(value: Any, minimum: int) -> bool:
    return isinstance(value, bool) or not isinstance(value, int) or value < minimum


def make_socket(ctx: zmq.Context, zmq_type: int, config: SocketConfig, bind: str | None = None,
                connect: str | None = None, *, subscribe: bytes = b"", zmtp_heartbeat: bool = True,
                security: CurveKeys | None = None, role: str | None = None) -> zmq.Socket:
    """A socket with every option of ``config`` applied, then bound and/or connected.

    Options are set before bind/connect because HWMs apply to pipes created afterwards. A SUB
    socket subscribes to ``subscribe`` (all messages by default: frame 0 is a msgpack header, so
    prefix topics are not useful; filter on the decoded kind instead). A ``bind`` of
    ``tcp://127.0.0.1:*`` picks a free port: read it back with :func:`bound_endpoint`. On PUB/SUB,
    a subscriber misses everything published before its subscription reached the publisher (the
    slow joiner): publishers of state re-send it, see :class:`RepublishTimer`.

    ``security`` (see :mod:`.security`) makes a binding socket a CURVE server and a connecting one a
    CURVE client; the binding process must also run :func:`.security.start_authenticator`, or libzmq
    admits any client key. ``role`` (a server's: "trajectories", "batches", "weights") is its ZAP domain,
    which decides whose keys it admits (:data:`.security.SOCKET_ROLES`).
    """
    if zmq_type not in _SUPPORTED_TYPES:
        raise ValueError(f"unsupported zmq socket type {zmq_type!r}")
    if bind is None and connect is None:
        raise ValueError("make_socket needs bind= or connect= (or both)")
    if security is not None and bind is not None and connect is not None:
        raise ValueError("a CURVE socket either binds (server) or connects (client), not both")
    sock = ctx.socket(zmq_type)
    try:
        _apply_options(sock, zmq_type, config, subscribe, zmtp_heartbeat)
        if security is not None:
            if bind is not None:
                apply_server(sock, security, role)
            else:
                apply_client(sock, security)
        if bind is not None:
            sock.bind(bind)
        if connect is not None:
            sock.connect(connect)
    except BaseException:
        sock.close(linger=0)
        raise
    return sock


def _apply_options(sock: zmq.Socket, zmq_type: int, config: SocketConfig, subscribe: bytes,
                   zmtp_heartbeat: bool = True) -> None:
    sock.setsockopt(zmq.LINGER, config.linger_ms)
    sock.setsockopt(zmq.SNDHWM, config.send_hwm)
    sock.setsockopt(zmq.RCVHWM, config.recv_hwm)
    sock.setsockopt(zmq.MAXMSGSIZE, config.max_message_bytes)
    sock.setsockopt(zmq.RCVTIMEO, config.recv_timeout_ms)
    sock.setsockopt(zmq.SNDTIMEO, config.send_timeout_ms)
    sock.setsockopt(zmq.RECONNECT_IVL, config.reconnect_ivl_ms)
    sock.setsockopt(zmq.RECONNECT_IVL_MAX, config.reconnect_ivl_max_ms)
    # ZMTP PING/PONG: libzmq itself drops a TCP connection whose peer went silent (e.g. a killed host)
    if zmtp_heartbeat and config.zmtp_heartbeats:
        interval_ms = int(config.heartbeat_interval_s * 1000)
        sock.setsockopt(zmq.HEARTBEAT_IVL, interval_ms)
        sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, interval_ms * config.heartbeat_liveness)
    if zmq_type == zmq.SUB:
        sock.setsockopt(zmq.SUBSCRIBE, subscribe)


def bound_endpoint(sock: zmq.Socket) -> str:
    """The endpoint the socket last bound, with the real port (after a ``:*`` or ``:0`` bind)."""
    endpoint = sock.getsockopt(zmq.LAST_ENDPOINT)
    return endpoint.decode() if isinstance(endpoint, bytes) else str(endpoint)


def send_message(sock: zmq.Socket, frames: Sequence[Any], flags: int = 0, *, copy: bool = False) -> bool:
    """Send one multipart message; False if it could not be queued (NOBLOCK or SNDTIMEO: EAGAIN).

    ``copy=False`` lets ZeroMQ send large frames straight from the caller's buffers (pyzmq still
    copies frames under its copy threshold); the buffers must not change until sent.
    """
    try:
        sock.send_multipart(frames, flags=flags, copy=copy)
    except zmq.Again:
        return False
    return True


def terminate_context(context: zmq.Context, timeout_s: float) -> bool:
    """``context.term()`` within ``timeout_s``, once the process's sockets are closed: it returns when
    libzmq has sent (or, past each socket's linger, dropped) what was queued and released the buffers of
    zero-copy frames, so the interpreter does not exit while libzmq still holds them (an actor that
    lingered to flush its batches and then exited without it could die of SIGSEGV). In a daemon thread,
    so a socket left open cannot hang the exit: False if the time ran out."""
    done = threading.Event()

    def term() -> None:
        context.term()
        done.set()

    threading.Thread(target=term, name="zmq-term", daemon=True).start()
    return done.wait(timeout_s)


def recv_message(sock: zmq.Socket, timeout_ms: int, *, copy: bool = False) -> list[Any] | None:
    """One multipart message, or None if none arrives within ``timeout_ms`` (>= 0; never infinite).

    With ``copy=False`` the frames are zmq.Frame objects whose buffers back the decoded arrays.
    A poll can report the socket readable before a whole message is there (under CURVE, as soon as a
    large message starts to arrive); the wait then goes on until ``timeout_ms`` is up.
    """
    if isinstance(timeout_ms, bool) or not isinstance(timeout_ms, int) or timeout_ms < 0:
        raise ValueError(f"timeout_ms must be an int >= 0, got {timeout_ms!r}")
    deadline = time.monotonic() + timeout_ms / 1000
    remaining_ms = timeout_ms
    while sock.poll(remaining_ms, zmq.POLLIN):
        try:
            return sock.recv_multipart(flags=zmq.NOBLOCK, copy=copy)
        except zmq.Again:
            remaining_ms = max(0, int((deadline - time.monotonic()) * 1000))
            if remaining_ms == 0:
                return None
    return None


class Heartbeat:
    """Paranoid Pirate liveness: ``beat()`` whenever anything arrives from the peer.

    The peer's remaining liveness drops by one per ``interval_s`` without a beat; it has
    ``expired()`` once ``liveness`` intervals pass in silence. ``send_due()`` / ``sent()`` pace
    our own heartbeats to the peer at the same interval.
    """

    def __init__(self, interval_s: float, liveness: int, clock: Clock = time.monotonic) -> None:
        if not interval_s > 0 or liveness < 1:
            raise ValueError(f"need interval_s > 0 and liveness >= 1, got {interval_s!r}, {liveness!r}")
        self.interval_s = interval_s
        self.max_liveness = liveness
        self._clock = clock
        self._last_heard = clock()
        self._last_sent = float("-inf")

    @classmethod
    def from_config(cls, config: SocketConfig, clock: Clock = time.monotonic) -> Heartbeat:
        return cls(config.heartbeat_interval_s, config.heartbeat_liveness, clock)

    def beat(self) -> None:
        self._last_heard = self._clock()

    @property
    def liveness(self) -> int:
        """Intervals left before the peer counts as dead (max_liveness right after a beat)."""
        missed = int((self._clock() - self._last_heard) // self.interval_s)
        return max(self.max_liveness - missed, 0)

    def expired(self) -> bool:
        return self.liveness == 0

    def send_due(self) -> bool:
        return self._clock() - self._last_sent >= self.interval_s

    def sent(self) -> None:
        self._last_sent = self._clock()


class RepublishTimer:
    """Says when the publisher should re-send its latest value for late joiners (see module doc)."""

    def __init__(self, interval_s: float, clock: Clock = time.monotonic) -> None:
        if not interval_s > 0:
            raise ValueError(f"interval_s must be > 0, got {interval_s!r}")
        self.interval_s = interval_s
        self._clock = clock
        self._last = float("-inf")

    def due(self) -> bool:
        return self._clock() - self._last >= self.interval_s

    def mark(self) -> None:
        """Call after every publish, new or repeated, so a fresh publish also resets the timer."""
        self._last = self._clock()
