"""The learner's batch channel to the replay: a DEALER that keeps ``batch_prefetch`` requests out (one
more for every batch taken), reopened afresh when the replay falls silent (the zguide's Lazy Pirate),
the batches it was sent whole and may be asked to use again (``batch_repeat``), and the checks a batch
passes before the learner uses it: its schema, :class:`TrajectoryBounds` (T, B, magnitudes, the actor id,
a weight version no newer than the newest published), and its actions within the action space.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable

import numpy as np
import zmq

from disastervc.common.algos.batch import TrajectoryBatch
from disastervc.common.cluster.config import ClusterConfig
from disastervc.common.telemetry import metrics as catalogue
from disastervc.common.telemetry.metrics import MetricsRegistry
from disastervc.common.training.run_spec import ResolvedRun
from disastervc.common.wire.bounds import TrajectoryBounds, with_frame_cap
from disastervc.common.wire.peer import Peer
from disastervc.common.wire.protocol import ProtocolError
from disastervc.common.wire.schemas import batch_repeat_schema, batch_schema
from disastervc.common.wire.security import CurveKeys
from disastervc.common.wire.sockets import make_socket, recv_message, send_message


class HeldBatches:
    """The batches this learner was sent whole, by the replay's ``batch_id``, the most recently used
    kept: a batch_repeat (a later use of one of them) is served from here. Only the current replay's
    batches are kept (a restarted replay numbers its batches afresh)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.replay: str | None = None
        self._batches: OrderedDict[int, TrajectoryBatch] = OrderedDict()

    def ids(self) -> list[int]:
        return list(self._batches)

    def keep(self, replay: str, batch_id: int, batch: TrajectoryBatch) -> None:
        if self.capacity == 0:
            return
        if replay != self.replay:
            self.replay = replay
            self._batches.clear()
        self._batches[batch_id] = batch
        self._batches.move_to_end(batch_id)
        while len(self._batches) > self.capacity:
            self._batches.popitem(last=False)

    def get(self, replay: str, batch_id: int) -> TrajectoryBatch | None:
        """The batch, or None; a batch_repeat from another replay (a restarted one, whose ids name
        other batches) also empties the store, so that the next requests list nothing of the old one."""
        if replay != self.replay:
            self.replay = replay
            self._batches.clear()
            return None
        batch = self._batches.get(batch_id)
        if batch is not None:
            self._batches.move_to_end(batch_id)
        return batch


class ReplayClient:
    """The learner's end of the batch channel (module docstring)."""

    def __init__(self, context: zmq.Context, cluster: ClusterConfig, keys: CurveKeys | None, peer: Peer,
                 run: ResolvedRun, bounds: TrajectoryBounds, held: HeldBatches,
                 weight_version: Callable[[], int], metrics: MetricsRegistry) -> None:
        """``weight_version``: the newest version the learner published (no batch may claim a newer one)."""
        self.context = context
        self.cluster = cluster
        self.keys = keys
        self.peer = peer
        self.env = run.env
        self.batch_size = run.algo.batch_size
        self.bounds = bounds
        self.held = held
        self.weight_version = weight_version
        components = self.env.n_action_components
        self.schemas = {"batch": batch_schema(self.env.obs_shape, components,
                                              bounds.decode_limits(self.env.obs_shape, components)),
                        "batch_repeat": batch_repeat_schema()}
        self.dealer: zmq.Socket | None = None
        self.m_batches = metrics.create(catalogue.LEARNER_BATCHES_RECEIVED)

    def open(self) -> None:
        """A fresh DEALER to the replay (closing the old one) with ``batch_prefetch`` requests out."""
        self.close()
        sockets = with_frame_cap(self.cluster.sockets, self.bounds.frame_bytes(self.env.obs_shape))
        self.dealer = make_socket(self.context, zmq.DEALER, sockets, connect=self.cluster.batches, security=self.keys)
        for _ in range(self.cluster.batch_prefetch):
            self._request()

    def close(self) -> None:
        if self.dealer is not None:
            self.dealer.close(linger=0)
            self.dealer = None

    def receive(self, timeout_ms: int) -> tuple[TrajectoryBatch, bool] | None:
        """The next batch and whether this is its first use (only a first use feeds the return
        normaliser: a batch the RER replays b_K times counts once), or None (nothing within
        ``timeout_ms``, or a batch that was rejected and counted)."""
        assert self.dealer is not None, "open() first"
        frames = recv_message(self.dealer, timeout_ms, copy=False)
        if frames is None:
            return None
        try:
            return self._take(frames)
        finally:
            self._request()  # keep the credit: one request out for every batch taken (listing it if held)

    def _request(self) -> None:
        assert self.dealer is not None
        meta = {"batch_size": self.batch_size, "held": self.held.ids()}
        send_message(self.dealer, self.peer.encode("batch_request", {}, meta), zmq.NOBLOCK)

    def _take(self, frames: list) -> tuple[TrajectoryBatch, bool] | None:
        message = self.peer.decode(frames, self.schemas, "a batch")
        if message is None:
            return None
        try:
            batch_id = message.meta.get("batch_id")  # required in a batch_repeat, optional in a batch
            self.bounds.check_actor_id(message.meta.get("actor_id"))  # a label: from a bounded set
            if message.kind == "batch_repeat":
                batch = self.held.get(message.sender, message.meta["batch_id"])  # an int: its schema requires it
                if batch is None:  # evicted here since the request listed it; the use is lost
                    raise ProtocolError("unknown_batch", f"batch_repeat of batch {batch_id}, "
                                                         "which this learner no longer holds")
                if message.arrays["uses"].shape != batch.weight_version.shape:
                    raise ProtocolError("shape", f"batch_repeat of batch {batch_id} with "
                                                 f"{message.arrays['uses'].shape[0]} sequences, it has "
                                                 f"{batch.n_sequences}")
            else:
                # the arrays are read-only views of the frames: the observations (all but a few kB of
                # the batch) stay so, Learner.update only reads them; the small arrays are copied
                arrays = {k: v if k == "obs" else np.array(v) for k, v in message.arrays.items() if k != "uses"}
                batch = TrajectoryBatch.from_arrays(arrays)
                self.bounds.check_shape(batch)  # first: what follows costs time per transition
                batch.validate(self.env.obs_shape, self.env.n_action_components, self.env.action_dims,
                               check_finite=False)  # decode checked it against the schema
                self.bounds.check(batch, message.meta.get("actor_id"), self.weight_version())
                if isinstance(batch_id, int) and not isinstance(batch_id, bool):
                    self.held.keep(message.sender, batch_id, batch)
        except ProtocolError as exc:
            self.peer.reject(exc.reason, "a batch", exc.detail)
            return None
        except ValueError as exc:
            self.peer.reject("invalid", "a batch", str(exc))
            return None
        self.m_batches.labels(actor=str(message.meta["actor_id"])).inc()
        uses = message.arrays.get("uses")  # optional in a batch: a batch without it is fresh
        first_use = message.kind == "batch" and (uses is None or int(uses.max(initial=1)) <= 1)
        return batch, first_use
