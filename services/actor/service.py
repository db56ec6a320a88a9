"""The actor process (Algorithm 1): steps a batch of DisasterSim envs with its copy of the policy,
PUSHes n-step trajectory batches to the replay, and takes the newest weights the learner PUBlishes.

A new actor waits for its first weights (the learner re-publishes the latest periodically, so an
actor joining after the last publish still gets them). It reports its weight version, policy lag,
finished episodes' metrics and where its time goes. With an episode log it also appends one JSON line
per finished episode (every one, where the metrics keep only the newest): the wall-clock time it was
handed to the actor, the actor's env steps then, and the episode's metrics.

On a stop it makes no further batch: one it was still making or waiting to send is counted as dropped
("stopped"), and the ones already queued leave for the replay within ``cluster.stop_flush_s``.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import TextIO

import numpy as np
import torch
import zmq

from disastervc.common.algos.policy import ActorPolicy
from disastervc.common.cluster.config import ClusterConfig
from disastervc.common.sim.batched import FinishedEpisode
from disastervc.common.sim.core import EPISODE_METRIC_NAMES
from disastervc.common.telemetry import metrics as catalogue
from disastervc.common.telemetry.metrics import MetricsRegistry
from disastervc.common.training.rollout import RolloutWorker
from disastervc.common.training.run_spec import ResolvedRun
from disastervc.common.wire.peer import Peer
from disastervc.common.wire.schemas import DecodeLimits, weights_schema
from disastervc.common.wire.security import load_service_keys, load_weights_signer
from disastervc.common.wire.sockets import make_socket, recv_message, send_message

log = logging.getLogger(__name__)
EPISODE_FIELDS = (*EPISODE_METRIC_NAMES, "collected_mbit", "dropped_mbit", "episode_length")


class NoWeightsError(RuntimeError):
    """No weights arrived from the learner within ``weights_wait_s``."""


class ActorService:
    """Owns the actor's sockets around a RolloutWorker."""

    def __init__(self, actor_id: int, run: ResolvedRun, cluster: ClusterConfig, metrics: MetricsRegistry,
                 n_envs: int | None = None, episode_log: Path | None = None) -> None:
        self.actor_id = actor_id
        self.train = train = run.train
        self.cluster = cluster
        self.algo, env = run.algo, run.env
        torch.set_num_threads(cluster.actor_threads)
        envs = run.make_envs(n_envs or run.envs_per_actor, copy=False)  # the worker copies each step's obs
        self.policy = ActorPolicy(env.obs_shape, env.n_uvs, env.action_dims, self.algo, device="cpu")
        self.worker = RolloutWorker(envs, self.policy, self.algo.unroll_length, seed=train.seed * 1000 + actor_id)
        self.context: zmq.Context = zmq.Context.instance()
        self.keys = load_service_keys(cluster, client="actor")  # None: no CURVE (every endpoint on loopback)
        # no frame cap below the socket's: libzmq would end this connection for good (no reconnect after a
        # protocol error), leaving the actor without weights; decode still holds a message to the policy's size
        self.sub = make_socket(self.context, zmq.SUB, cluster.sockets, connect=cluster.weights, security=self.keys)
        tensor_bytes = sum(t.numel() * t.element_size() for t in self.policy.model.state_dict().values())
        self.push = make_socket(self.context, zmq.PUSH, cluster.sockets, connect=cluster.trajectories,
                                zmtp_heartbeat=False, security=self.keys)  # the replay pushes back by not reading
        self.peer = Peer(f"actor{actor_id}", metrics, log)
        self.newest_seen = 0
        self.weights_sender = ""
        header_bytes = DecodeLimits().max_header_bytes
        self.schema = weights_schema(DecodeLimits(max_message_bytes=2 * (tensor_bytes + header_bytes)))
        self.signer = load_weights_signer(cluster)  # set: only weights that verify are loaded
        self._metrics(metrics)
        self.episode_log = open_episode_log(episode_log)

    def _metrics(self, metrics: MetricsRegistry) -> None:
        label = str(self.actor_id)
        self.m_env_steps = metrics.create(catalogue.ENV_STEPS)
        self.m_episodes = metrics.create(catalogue.EPISODES)
        self.m_episode = {name: metrics.create(spec) for name, spec in catalogue.EPISODE_METRICS.items()}
        self.m_sent = metrics.create(catalogue.TRAJECTORIES_SENT)
        self.m_dropped = metrics.create(catalogue.TRAJECTORIES_DROPPED)
        self.m_version = metrics.create(catalogue.WEIGHT_VERSION).labels(actor=label)
        self.m_lag = metrics.create(catalogue.ACTOR_POLICY_LAG).labels(actor=label)
        self.m_latency = metrics.create(catalogue.WEIGHT_BROADCAST_LATENCY)
        self.m_blocked = metrics.create(catalogue.ACTOR_SEND_BLOCKED)
        self.m_seconds = metrics.create(catalogue.ACTOR_SECONDS)

    # -- weights --------------------------------------------------------------------------------------
    def _take_weights(self, timeout_ms: int) -> bool:
        """Drain the SUB socket and load the newest weights; True if new weights were loaded."""
        newest = None
        frames = recv_message(self.sub, timeout_ms, copy=False)
        while frames is not None:
            message = self.peer.decode(frames, self.schema, "weights", signer=self.signer)
            if message is not None:
                # a restarted learner (new sender id) may count versions from a lower number again
                if message.sender != self.weights_sender:
                    newest, self.weights_sender, self.newest_seen = message, message.sender, 0
                elif message.meta["version"] > max(self.policy.version, newest.meta["version"] if newest else 0):
                    newest = message
                self.newest_seen = max(self.newest_seen, message.meta["version"])
            frames = recv_message(self.sub, 0, copy=False)
        if newest is None:
            return False
        try:
            self.policy.load_weights(int(newest.meta["version"]), {k: np.array(v) for k, v in newest.arrays.items()})
        except ValueError as exc:
            self.peer.reject("invalid", "weights", f"they do not fit the policy: {exc}")
            return False
        published_at = newest.meta.get("published_at")
        if isinstance(published_at, float):
            self.m_latency.observe(max(time.time() - published_at, 0.0))
        self.m_version.set(self.policy.version)
        return True

    def wait_for_weights(self, stop) -> None:  # noqa: ANN001
        deadline = time.monotonic() + self.cluster.weights_wait_s
        while not stop.is_set():
            if self._take_weights(timeout_ms=500):
                log.info("actor %d: weights version %d", self.actor_id, self.policy.version)
                return
            if time.monotonic() > deadline:
                raise NoWeightsError(f"no weights from {self.cluster.weights} within {self.cluster.weights_wait_s} s")

    # -- the loop -------------------------------------------------------------------------------------
    def run(self, stop, max_env_steps: int | None = None) -> None:  # noqa: ANN001
        log.info("actor %d: %d envs, trajectories to %s, weights from %s", self.actor_id,
                 self.worker.envs.n_envs, self.cluster.trajectories, self.cluster.weights)
        try:
            self.wait_for_weights(stop)
            while not stop.is_set() and (max_env_steps is None or self.worker.env_steps < max_env_steps):
                started = time.perf_counter()
                self._take_weights(timeout_ms=0)
                batch, finished, timing = self.worker.collect()
                self.m_env_steps.inc(batch.n_transitions)
                self._record_episodes(finished)
                encoded = time.perf_counter()
                meta = {"actor_id": self.actor_id, "episodes": [_episode_meta(e) for e in finished]}
                frames = self.peer.encode("trajectory", batch.arrays(), meta)
                queued = time.perf_counter()
                sent = self._send(frames, stop)
                if sent:
                    self.m_sent.inc()
                else:
                    self.m_dropped.labels(reason="stopped").inc()
                done = time.perf_counter()
                self.m_lag.set(self.newest_seen - self.policy.version)
                self.m_seconds.labels(part="env").inc(timing.env_s)
                self.m_seconds.labels(part="policy").inc(timing.policy_s)
                self.m_seconds.labels(part="encode").inc(queued - encoded)
                # a send blocks while the replay pushes back (high-water mark): idle, not overhead
                self.m_seconds.labels(part="waiting").inc(done - queued)
                self.m_seconds.labels(part="other").inc(max(encoded - started - timing.env_s - timing.policy_s, 0))
        finally:
            if self.episode_log is not None:
                self.episode_log.close()
            self.sub.close(linger=0)
            # the batches still queued leave for the replay, which reads on while the actors stop; what
            # cannot leave within stop_flush_s (a replay gone) is what summary.json reports as lost
            self.push.close(linger=int(self.cluster.stop_flush_s * 1000))

    def _send(self, frames: list, stop) -> bool:  # noqa: ANN001
        """Send, waiting while the replay pushes back (its queue is full); False only if stopped first
        (the batch is then counted as dropped with reason "stopped": made, never sent). Waiting here is
        the flow control that keeps actors from outrunning the learner."""
        while not stop.is_set():
            if send_message(self.push, frames):
                return True
            self.m_blocked.inc()
        return False

    def _record_episodes(self, finished: list[FinishedEpisode]) -> None:
        now, episode_log = time.time(), self.episode_log
        for episode in finished:
            self.m_episodes.inc()
            for name, gauge in self.m_episode.items():
                gauge.set(getattr(episode, name) * catalogue.EPISODE_GAUGE_SCALE.get(name, 1.0))
            if episode_log is not None:
                line = {"time": round(now, 3), "actor": self.actor_id, "actor_env_steps": self.worker.env_steps,
                        **_episode_meta(episode)}
                episode_log.write(json.dumps(line) + "\n")
        if episode_log is not None and finished:
            episode_log.flush()


def open_episode_log(path: Path | None) -> TextIO | None:
    """The episode log opened for appending (a restarted actor goes on in the same file), its folder made;
    None without a path. ValueError naming the file when it cannot be opened."""
    if path is None:
        return None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return path.open("a", encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"cannot open the episode log {path}: {exc.strerror or exc}") from None


def read_episode_log(path: Path) -> list[dict[str, float]]:
    """The lines of an episode log; a last line cut short (the actor killed while writing) is left out."""
    lines = []
    for text in path.read_text(encoding="utf-8").splitlines():
        try:
            lines.append(json.loads(text))
        except json.JSONDecodeError:
            continue
    return lines


def _episode_meta(episode: FinishedEpisode) -> dict[str, float]:
    return {name: float(getattr(episode, name)) for name in EPISODE_FIELDS}
