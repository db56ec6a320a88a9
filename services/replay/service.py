"""The RER service: PULLs trajectory batches from actors, holds at most b_M, serves each at most b_K
times to the learner by Algorithm 2 (the pure structure is RepetitiveReplay).

The learner asks on a ROUTER socket (``batch_request``) and keeps requests outstanding; a request is
answered the moment a batch is held, so the learner never waits while one is available. When the
learner is slow, memory stays bounded: the replay stops reading while all b_M slots are held, so the
PULL socket's high-water mark pushes back on the actors.

Each batch gets a ``batch_id``. A learner that keeps the batches it was sent lists their ids in its
requests (``held``); a use of a batch it holds goes out as a ``batch_repeat`` of a few hundred bytes
(the batch id and the new use counts) instead of the batch's megabytes again, so of b_K uses only the
first moves the batch over the network.

What a peer may cost: a trajectory is checked against :class:`TrajectoryBounds` (T, B, magnitudes,
actor id) before it is stored, and its frames are capped at the largest an honest one has (MAXMSGSIZE,
before libzmq buffers them). A learner connection may keep at most ``2 * batch_prefetch`` requests
outstanding (more are rejected as "flood"), and a connection that ever flooded is served only when no
other request waits, so a flood cannot take batches from a learner that keeps to its credit. Every send
is non-blocking, and a connection whose pipe is full (it asks and does not read) loses all its requests
instead of stalling the loop.

Intake is fair per actor, not per connection (:mod:`.intake`): an actor that took more than
``cluster.intake_max_share`` times an equal share of the last ``cluster.intake_window_batches`` batches
gets a free slot only when no other actor's batch waits; one batch of it is set aside meanwhile and what
else it sends is refused, counted per actor in ``dvc_replay_intake_batches_total{actor, outcome}``
(outcome: accepted, set_aside, refused) and as a rejected trajectory (reason "over_share"). So a flooding
actor, or one with many connections, cannot starve the others, and the intake never idles for fairness's
sake. The actor id is the one the message carries, checked to be in range, not authenticated: under
CURVE only holders of an actor key can send at all.

A stop is orderly: ``dvc-cluster up`` first tells the replay that the run is stopping (SIGUSR1, see
:class:`~disastervc.services.runtime.DrainRequest`), then stops the actors, which flush what they queued,
and the replay last; from SIGUSR1 on it reads every trajectory that arrives, and after its SIGTERM until
none has come for ``cluster.stop_flush_s``. What arrives then is decoded and counted as in flight at the
stop (``dvc_trajectory_batches_in_flight_at_stop_total``), not stored, so summary.json does not report it
as lost. A SIGTERM alone (someone else's, while the run goes on) ends the replay at once.
"""

from __future__ import annotations

import logging
import time
from collections import Counter, OrderedDict, deque
from dataclasses import dataclass

import numpy as np
import zmq

from disastervc.common.algos.batch import TrajectoryBatch
from disastervc.common.algos.rer import RepetitiveReplay
from disastervc.common.cluster.config import ClusterConfig
from disastervc.common.telemetry import metrics as catalogue
from disastervc.common.telemetry.logging_setup import RateLimitedLogger
from disastervc.common.telemetry.metrics import MetricsRegistry
from disastervc.common.wire.bounds import TrajectoryBounds, with_frame_cap
from disastervc.common.wire.peer import Peer
from disastervc.common.wire.protocol import Message, ProtocolError
from disastervc.common.wire.schemas import MAX_HELD_BATCHES, batch_request_schema, trajectory_schema
from disastervc.common.wire.security import load_service_keys
from disastervc.common.wire.sockets import make_socket, recv_message, send_message
from disastervc.services.replay.intake import FairIntake

log = logging.getLogger(__name__)
DRAIN_PER_POLL = 16
MAX_FLOODERS = 4096
"""Connections remembered as having flooded (the least recent forgotten), so reconnecting cannot grow it."""


@dataclass
class StoredBatch:
    batch: TrajectoryBatch
    actor_id: int
    batch_id: int


@dataclass(frozen=True)
class Request:
    """One outstanding batch_request: the learner connection it came on and the batch ids it holds."""

    identity: bytes
    held: frozenset[int]


def held_batch_ids(meta: dict) -> frozenset[int]:
    """The ``held`` ids of a batch_request's meta (none if absent); ProtocolError("meta") unless a list
    of at most MAX_HELD_BATCHES ints >= 0."""
    held = meta.get("held", [])
    if (not isinstance(held, list) or len(held) > MAX_HELD_BATCHES
            or not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in held)):
        raise ProtocolError("meta", f"held must be a list of at most {MAX_HELD_BATCHES} batch ids, "
                                    f"got {held!r:.80}")
    return frozenset(held)


class ReplayService:
    """Owns the sockets around one RepetitiveReplay; ``run(stop)`` serves until ``stop.is_set()``.

    ``bounds`` (:func:`~disastervc.common.wire.bounds.bounds_for_run`) are what every trajectory is
    checked against; None (in-process tests with hand-made batches) checks dtypes, shapes and actions only.
    """

    def __init__(self, cluster: ClusterConfig, capacity: int, max_uses: int, obs_shape: tuple[int, int, int, int],
                 n_action_components: int, metrics: MetricsRegistry,
                 action_dims: tuple[int, ...] | None = None, bounds: TrajectoryBounds | None = None) -> None:
        self.cluster = cluster
        self.action_dims = action_dims
        self.obs_shape = obs_shape
        self.n_action_components = n_action_components
        self.bounds = bounds
        # libzmq drops a peer that sends a larger frame before buffering it
        pull_sockets = with_frame_cap(cluster.sockets, bounds.frame_bytes(self.obs_shape) if bounds else None)
        request_sockets = with_frame_cap(cluster.sockets, batch_request_schema().limits.max_message_bytes)
        self.replay: RepetitiveReplay[StoredBatch] = RepetitiveReplay(capacity, max_uses)
        self.context: zmq.Context = zmq.Context.instance()
        self.keys = load_service_keys(cluster, server=True)  # None: no CURVE (every endpoint on loopback)
        self.peer = Peer("replay", metrics, log, context=self.context, server_keys=self.keys)
        # no ZMTP heartbeats: it stops reading on purpose when full
        self.pull = make_socket(self.context, zmq.PULL, pull_sockets, bind=cluster.trajectories,
                                zmtp_heartbeat=False, security=self.keys, role="trajectories")
        self.router = make_socket(self.context, zmq.ROUTER, request_sockets, bind=cluster.batches,
                                  security=self.keys, role="batches")
        self.router.setsockopt(zmq.ROUTER_MANDATORY, 1)  # a vanished learner is an error, not a silent drop
        self.waiting: deque[Request] = deque()
        self.outstanding: Counter[bytes] = Counter()  # requests waiting, per learner connection
        self.max_outstanding = 2 * cluster.batch_prefetch  # twice what an honest learner keeps out
        self.flooders: OrderedDict[bytes, None] = OrderedDict()
        self.intake: FairIntake[TrajectoryBatch] = FairIntake(cluster.intake_window_batches, cluster.intake_max_share)
        self.next_batch_id = 0
        self.arrived_at_stop = 0
        limits = bounds.decode_limits(self.obs_shape, n_action_components) if bounds else None
        self.trajectory_schema = trajectory_schema(self.obs_shape, n_action_components, limits)
        self.request_schema = batch_request_schema()
        self.warnings = RateLimitedLogger(log, interval_s=10.0)
        self._metrics(metrics)

    def _metrics(self, metrics: MetricsRegistry) -> None:
        self.m_received = metrics.create(catalogue.TRAJECTORIES_RECEIVED)
        self.m_rejected_trajectories = metrics.create(catalogue.TRAJECTORIES_REJECTED)
        self.m_intake = metrics.create(catalogue.REPLAY_INTAKE)
        self.m_in_flight_at_stop = metrics.create(catalogue.TRAJECTORIES_IN_FLIGHT_AT_STOP)
        self.m_served = metrics.create(catalogue.REPLAY_BATCHES_SERVED)
        self.m_repeats = metrics.create(catalogue.REPLAY_BATCHES_REPEATED)
        self.m_dropped_batches = metrics.create(catalogue.REPLAY_BATCHES_DROPPED)
        self.m_dropped_transitions = metrics.create(catalogue.REPLAY_TRANSITIONS_DROPPED)
        self.m_occupancy = metrics.create(catalogue.REPLAY_OCCUPANCY)
        self.m_capacity = metrics.create(catalogue.REPLAY_CAPACITY)
        self.m_capacity.set(self.replay.capacity)
        self.m_uses = metrics.create(catalogue.REPLAY_USES.with_buckets(
            float(k) for k in range(1, self.replay.max_uses + 1)))
        self.m_stale = metrics.create(catalogue.REPLAY_STALE_REQUESTS)
        self.m_waiting = metrics.create(catalogue.REPLAY_REQUESTS_WAITING)
        self.m_dropped_requests = metrics.create(catalogue.REPLAY_REQUESTS_DROPPED)

    def run(self, stop, drain=None) -> None:  # noqa: ANN001 - StopSignal or threading.Event; DrainRequest
        """Serve until ``stop``. Once ``drain`` is set (the run is stopping: the actors stop and flush),
        every trajectory that arrives is counted as in flight at the stop instead of stored, and after
        ``stop`` the replay reads on until they stop coming; without it, ``stop`` ends it at once."""
        with_trajectories, requests_only = zmq.Poller(), zmq.Poller()
        with_trajectories.register(self.pull, zmq.POLLIN)
        for poller in (with_trajectories, requests_only):
            poller.register(self.router, zmq.POLLIN)
        log.info("replay: trajectories on %s, batches on %s, b_M=%d b_K=%d", self.cluster.trajectories,
                 self.cluster.batches, self.replay.capacity, self.replay.max_uses)
        while not stop.is_set():
            stopping = drain is not None and drain.is_set()
            # while full, do not even poll the trajectories: they wait in the socket (back-pressure)
            poller = with_trajectories if stopping or self._has_room() else requests_only
            set_aside_fits = not stopping and bool(len(self.intake)) and self._has_room()
            ready = dict(poller.poll(timeout=0 if set_aside_fits else 100))
            if stopping:
                self._count_in_flight(quiet_ms=0, deadline=time.monotonic() + 0.1)  # requests are served too
            elif self.pull in ready or set_aside_fits:
                self._drain_trajectories()
            if self.router in ready:
                self._drain_requests()
            self._answer_requests()
        if drain is not None and drain.is_set():
            self._drain_at_stop()
        self.m_in_flight_at_stop.inc(len(self.intake.drain()))  # arrived, never stored
        self.close()

    def _count_in_flight(self, quiet_ms: int, deadline: float) -> None:
        """Read trajectories until none comes within ``quiet_ms`` (0: only those already there) or until
        ``deadline``: each one that decodes is counted as in flight at the stop (not validated further: it
        is not stored), one that does not as rejected."""
        while time.monotonic() < deadline:
            frames = recv_message(self.pull, min(quiet_ms, max(int((deadline - time.monotonic()) * 1000), 0)),
                                  copy=False)
            if frames is None:
                return
            if self._decoded(frames) is not None:
                self.m_in_flight_at_stop.inc()
                self.arrived_at_stop += 1

    def _drain_at_stop(self) -> None:
        """After the stop: read on until no trajectory has come for ``stop_flush_s`` (the actors have
        stopped and flushed), within ``stop_timeout_s / 2``."""
        started = time.monotonic()
        deadline = started + self.cluster.stop_timeout_s / 2
        self._count_in_flight(int(self.cluster.stop_flush_s * 1000), deadline)
        if time.monotonic() >= deadline:
            log.warning("replay: trajectories still arriving after %.1f s of stopping (stop_timeout_s / 2): what "
                        "is left in the sockets is reported as lost", time.monotonic() - started)
        log.info("replay: %d trajectory batches arrived while the run stopped (in flight at the stop, not stored)",
                 self.arrived_at_stop)

    def _has_room(self) -> bool:
        """Take a new batch only into a free slot (Algorithm 2: a batch is replaced once it reached b_K
        uses). While every slot is held, new batches stay queued and the PULL high-water mark pushes
        back on the actors, which then wait and leave the cores to the learner instead of having their
        work thrown away."""
        return self.replay.occupancy < self.replay.capacity

    def _drain_trajectories(self) -> None:
        """Fill free slots: first a set-aside batch whose actor is within its share again, then what
        arrives, then (nothing else waits) the oldest set-aside batch."""
        for _ in range(DRAIN_PER_POLL):
            if not self._has_room():
                return
            within = self.intake.next_set_aside(only_within_share=True)
            if within is not None:
                self._store(*within)
                continue
            frames = recv_message(self.pull, 0, copy=False)
            if frames is None:
                oldest = self.intake.next_set_aside(only_within_share=False)
                if oldest is not None:
                    self._store(*oldest)
                return
            self._offer(frames)

    def _offer(self, frames: list) -> None:
        """A trajectory from the socket: stored, set aside or refused by its actor's share (see :mod:`.intake`)."""
        message = self._decoded(frames)
        if message is None:
            return
        actor_id = int(message.meta["actor_id"])
        over_share = self.intake.over_share(actor_id)
        if over_share and self.intake.has_set_aside(actor_id):  # refused unchecked: a flood costs a decode
            self.m_intake.labels(actor=str(actor_id), outcome="refused").inc()
            self._reject("over_share", f"actor {actor_id} took more than its share of the last "
                                       f"{self.intake.window} batches and has one waiting", trajectory=True)
            return
        batch = self._validated(message)
        if batch is None:
            return
        if over_share:
            self.intake.set_aside(actor_id, batch)
            self.m_intake.labels(actor=str(actor_id), outcome="set_aside").inc()
            return
        self._store(actor_id, batch)

    def _store(self, actor_id: int, batch: TrajectoryBatch) -> None:
        self.intake.taken(actor_id)
        self.m_intake.labels(actor=str(actor_id), outcome="accepted").inc()
        before = self.replay.dropped_transitions
        before_batches = self.replay.dropped_batches
        self.replay.add(StoredBatch(batch=batch, actor_id=actor_id, batch_id=self.next_batch_id), batch.n_transitions)
        self.next_batch_id += 1
        self.m_received.inc()
        self.m_dropped_transitions.inc(self.replay.dropped_transitions - before)
        self.m_dropped_batches.inc(self.replay.dropped_batches - before_batches)
        self.m_occupancy.set(self.replay.occupancy)

    def _decoded(self, frames: list) -> Message | None:
        """The message, its frames and actor id checked, or None when it was rejected (counted by reason)."""
        try:
            message = self.peer.parse(frames, self.trajectory_schema)
            if self.bounds is not None:
                self.bounds.check_actor_id(message.meta["actor_id"])
        except ProtocolError as exc:
            self._reject(exc.reason, exc.detail, trajectory=True)
            return None
        return message

    def _validated(self, message: Message) -> TrajectoryBatch | None:
        """The message's batch once its shape, actions and magnitudes are checked, or None (counted)."""
        try:
            batch = TrajectoryBatch.from_arrays(message.arrays)
            if self.bounds is not None:
                self.bounds.check_shape(batch)  # first: what follows costs time per transition
            batch.validate(self.obs_shape, self.n_action_components, self.action_dims,
                           check_finite=False)  # decode checked it against the schema
            if self.bounds is not None:
                self.bounds.check(batch, message.meta["actor_id"])
        except ProtocolError as exc:
            self._reject(exc.reason, exc.detail, trajectory=True)
            return None
        except ValueError as exc:
            self._reject("invalid", str(exc), trajectory=True)
            return None
        return batch

    def _reject(self, reason: str, detail: str, trajectory: bool = False) -> None:
        if trajectory:  # counted apart too: the summary's lost batches are those neither taken nor refused
            self.m_rejected_trajectories.labels(reason=reason).inc()
        self.peer.reject(reason, "a trajectory batch" if trajectory else "a batch request", detail)

    def _drain_requests(self) -> None:
        for _ in range(DRAIN_PER_POLL):
            frames = recv_message(self.router, 0, copy=False)
            if frames is None:
                return
            identity = bytes(getattr(frames[0], "buffer", frames[0]))
            try:
                held = held_batch_ids(self.peer.parse(frames[1:], self.request_schema).meta)
                if self.outstanding[identity] >= self.max_outstanding:
                    self._remember_flooder(identity)
                    raise ProtocolError("flood", f"a connection asked for more than {self.max_outstanding} "
                                                 "batches at once (2 x cluster.batch_prefetch)")
            except ProtocolError as exc:
                self._reject(exc.reason, exc.detail)
                continue
            self.waiting.append(Request(identity, held))
            self.outstanding[identity] += 1
        self.m_waiting.set(len(self.waiting))

    def _answer_requests(self) -> None:
        while self.waiting and self.replay.occupancy:
            stored, used = self.replay.peek(), self.replay.peek_uses()
            if stored is None or used is None:
                return
            request, repeat = self._send_to_a_waiting_learner(stored, used + 1)
            if request is None:
                break  # only stale requests were waiting: the batch keeps its use for a live learner
            self.replay.sample()  # the use counts once the batch is on its way
            self.m_served.inc()
            if repeat:
                self.m_repeats.inc()
            self.m_uses.observe(used + 1)
        self.m_occupancy.set(self.replay.occupancy)
        self.m_waiting.set(len(self.waiting))

    def _frames_for(self, stored: StoredBatch, use: int, repeat: bool) -> list:
        """The whole batch, or only its id and the count ``use`` this is where the learner holds it already."""
        uses = np.full(stored.batch.n_sequences, use, dtype=np.int64)
        meta = {"actor_id": stored.actor_id, "sent_at": time.time(), "batch_id": stored.batch_id}
        if repeat:
            return self.peer.encode("batch_repeat", {"uses": uses}, meta)
        return self.peer.encode("batch", {**stored.batch.arrays(), "uses": uses}, meta)

    def _send_to_a_waiting_learner(self, stored: StoredBatch, use: int) -> tuple[Request | None, bool]:
        """Offer the batch's ``use``-th use to the oldest request whose learner connection still exists (a
        learner that reconnected, Lazy Pirate, left requests behind under an identity that is gone): the
        request it went to (None if none) and whether it went as a repeat of a batch that learner holds."""
        while self.waiting:
            request = self._next_request()
            self._forget_one(request.identity)
            repeat = stored.batch_id in request.held
            try:
                if send_message(self.router, [request.identity, *self._frames_for(stored, use, repeat)], zmq.NOBLOCK):
                    return request, repeat
                self._drop_connection(request.identity, "full_pipe")  # asks and does not read
            except zmq.ZMQError as exc:
                if exc.errno != zmq.EHOSTUNREACH:
                    raise
                self.m_stale.inc()
                self._drop_connection(request.identity, "gone")
        return None, False

    def _remember_flooder(self, identity: bytes) -> None:
        self.flooders[identity] = None
        self.flooders.move_to_end(identity)
        if len(self.flooders) > MAX_FLOODERS:
            self.flooders.popitem(last=False)

    def _next_request(self) -> Request:
        """The oldest request of a connection that never flooded, else the oldest of all."""
        for index, request in enumerate(self.waiting):
            if request.identity not in self.flooders:
                del self.waiting[index]
                return request
        return self.waiting.popleft()

    def _forget_one(self, identity: bytes) -> None:
        self.outstanding[identity] -= 1
        if self.outstanding[identity] <= 0:
            del self.outstanding[identity]

    def _drop_connection(self, identity: bytes, reason: str) -> None:
        """Every waiting request of ``identity``: none of them can be answered now."""
        dropped = self.outstanding.pop(identity, 0)
        if dropped:
            self.waiting = deque(request for request in self.waiting if request.identity != identity)
        self.m_dropped_requests.labels(reason=reason).inc(dropped + 1)
        self.warnings.warning(f"dropped-{reason}", "dropped %d waiting requests of a learner connection (%s)",
                                dropped + 1, reason)

    def close(self) -> None:
        self.pull.close(linger=0)
        self.router.close(linger=0)
        self.peer.close()  # after the server sockets: its authenticator guards their handshakes
        stats = self.replay.stats()
        log.info("replay stopped: added %d, served %d, dropped %d batches (%d transitions)",
                 stats.added_total, stats.served_total, stats.dropped_batches, stats.dropped_transitions)
