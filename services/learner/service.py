"""The learner process: asks the replay for batches (DEALER), updates the pure Learner, publishes
versioned weights (PUB) every t_sync updates and re-publishes the latest for late joiners, syncs the
target every t_tar (inside Learner), checkpoints every N updates and at shutdown, and resumes from its
newest checkpoint. Each statistic of its newest update is a gauge (``dvc_learner_update_stat{stat=...}``):
``dvc-cluster up`` writes them into TensorBoard as ``learner/...`` on the run's env-step axis, which only
the coordinator knows (the curves of ``dvc-train``), so the learner writes no event files itself.

``ca2c`` is synchronous advantage actor-critic: with ``synchronous=True`` the learner steps its own
envs with the current weights and updates on each fresh batch (no actors, no replay).

The batch channel to the replay, and the checks a batch from the wire passes before it is used or
kept, are :class:`~disastervc.services.learner.batches.ReplayClient`'s; an update whose loss or
gradient norm is still not finite is skipped and counted (``dvc_learner_updates_skipped_total``).
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import numpy as np
import torch
import zmq

from disastervc.common.algos.batch import TrajectoryBatch
from disastervc.common.algos.learner import Learner
from disastervc.common.algos.policy import ActorPolicy
from disastervc.common.cluster.config import ClusterConfig
from disastervc.common.sim.batched import FinishedEpisode
from disastervc.common.telemetry import metrics as catalogue
from disastervc.common.telemetry.logging_setup import RateLimitedLogger
from disastervc.common.telemetry.metrics import MetricsRegistry
from disastervc.common.training.checkpoint import resume_training, save_training_checkpoint
from disastervc.common.training.episodes import EpisodeTracker
from disastervc.common.training.local_rounds import LocalRounds, replay_for
from disastervc.common.training.rollout import RolloutWorker
from disastervc.common.training.run_spec import ResolvedRun
from disastervc.common.training.scalars import stats_to_dict
from disastervc.common.wire.bounds import bounds_for_run
from disastervc.common.wire.peer import Peer
from disastervc.common.wire.schemas import MAX_HELD_BATCHES
from disastervc.common.wire.security import (
    load_service_keys,
    load_weights_signer,
)
from disastervc.common.wire.sockets import Heartbeat, RepublishTimer, make_socket, send_message
from disastervc.services.learner.batches import HeldBatches, ReplayClient

log = logging.getLogger(__name__)
LOSS_TERMS = ("total_loss", "policy_loss", "value_loss", "entropy", "pc_loss")


class LearnerService:
    """Owns the sockets, checkpoints and metrics around one pure Learner."""

    def __init__(self, run: ResolvedRun, cluster: ClusterConfig, metrics: MetricsRegistry,
                 synchronous: bool = False) -> None:
        self.run_spec = run
        self.train = train = run.train
        self.cluster = cluster
        self.run_dir = Path(train.run_dir)
        self.scene, self.algo, self.env = run.scene, run.algo, run.env
        torch.set_num_threads(cluster.learner_threads or max(1, (os.cpu_count() or 1) - train.actors))
        self.obs_shape, self.n_uvs, self.action_dims = self.env.obs_shape, self.env.n_uvs, self.env.action_dims
        self.learner = Learner(self.algo, self.obs_shape, self.n_uvs, self.action_dims, device=train.device)
        self.env_steps = 0
        self.fresh_transitions = 0
        """Transitions of first uses trained on (env steps learned from), the progress of lr_schedule."""
        self.tracker = EpisodeTracker()
        if train.resume:
            self._resume()
        self.synchronous = synchronous
        self.context: zmq.Context = zmq.Context.instance()
        # a server for the actors (PUB) and a client of the replay (DEALER); None: no CURVE
        self.keys = load_service_keys(cluster, server=True, client="learner")
        self.peer = Peer("learner", metrics, log, context=self.context, server_keys=self.keys)
        self.pub = make_socket(self.context, zmq.PUB, cluster.sockets, bind=cluster.weights, security=self.keys,
                               role="weights")
        self.signer = load_weights_signer(cluster)  # None: weights go unsigned
        self.latest: tuple[int, dict[str, np.ndarray]] = self.learner.publish_weights()
        self.republish = RepublishTimer(cluster.republish_interval_s)
        held = cluster.learner_held_batches
        if held is None:
            held = min(self.algo.b_M + cluster.batch_prefetch + 2, MAX_HELD_BATCHES) if self.algo.use_rer else 0
        self.batches = ReplayClient(self.context, cluster, self.keys, self.peer, run, bounds_for_run(run, cluster),
                                    HeldBatches(held), lambda: self.learner.weight_version, metrics)
        self.warnings = RateLimitedLogger(log, interval_s=10.0)
        self.last_checkpoint_update = self.learner.updates
        self._metrics(metrics)

    def _metrics(self, metrics: MetricsRegistry) -> None:
        self.m_updates = metrics.create(catalogue.LEARNER_UPDATES)
        self.m_updates.inc(self.learner.updates)  # resumed runs continue their count
        self.m_transitions = metrics.create(catalogue.LEARNER_TRANSITIONS)
        self.m_rate = metrics.create(catalogue.LEARNER_TRANSITIONS_RATE)
        self.m_loss = metrics.create(catalogue.LEARNER_LOSS)
        self.m_stats = metrics.create(catalogue.LEARNER_UPDATE_STAT)
        self.m_lag = metrics.create(catalogue.POLICY_LAG)
        self.m_published = metrics.create(catalogue.WEIGHTS_PUBLISHED)
        self.m_version = metrics.create(catalogue.LEARNER_WEIGHT_VERSION)
        self.m_wait = metrics.create(catalogue.LEARNER_WAIT_SECONDS)
        self.m_update_s = metrics.create(catalogue.LEARNER_UPDATE_SECONDS)
        self.m_checkpoints = metrics.create(catalogue.LEARNER_CHECKPOINTS)
        self.m_skipped = metrics.create(catalogue.LEARNER_UPDATES_SKIPPED)
        self.m_env_steps = metrics.create(catalogue.ENV_STEPS)  # synchronous mode only
        self.m_episodes = metrics.create(catalogue.EPISODES)
        self.m_episode = {name: metrics.create(spec) for name, spec in catalogue.EPISODE_METRICS.items()}

    def _resume(self) -> None:
        resumed = resume_training(self.run_dir / "checkpoints", self.learner, map_location=self.train.device)
        if resumed is None:  # a learner restarted before its first checkpoint
            log.warning("--resume: no checkpoint in %s, starting fresh", self.run_dir / "checkpoints")
            return
        self.env_steps, self.fresh_transitions = resumed.env_steps, resumed.fresh_transitions
        self.tracker.episodes = resumed.episodes
        log.info("resumed from %s: update %d, weight version %d", resumed.path, self.learner.updates,
                 self.learner.weight_version)

    # -- weights ------------------------------------------------------------------------------------
    def _publish(self, version: int, weights: dict[str, np.ndarray]) -> None:
        meta = {"version": version, "updates": self.learner.updates, "published_at": time.time()}
        frames = self.peer.encode("weights", weights, meta, signer=self.signer)
        send_message(self.pub, frames, zmq.NOBLOCK)
        self.republish.mark()
        self.m_version.set(version)

    def _publish_if_due(self) -> None:
        if self.learner.should_publish():
            self.latest = self.learner.publish_weights()
            self._publish(*self.latest)
            self.m_published.inc()
        elif self.republish.due():
            self._publish(*self.latest)

    # -- the loop -------------------------------------------------------------------------------------
    def run(self, stop) -> None:  # noqa: ANN001 - StopSignal or threading.Event
        self._publish(*self.latest)
        log.info("learner %s on %s: weights on %s, batches from %s, update %d", self.algo.name,
                 self.train.device, self.cluster.weights, self.cluster.batches, self.learner.updates)
        try:
            if self.synchronous:
                self._run_synchronous(stop)
            else:
                self._run_from_replay(stop)
        finally:
            self.checkpoint()
            self.pub.close(linger=0)
            self.batches.close()
            self.peer.close()  # after the server socket its authenticator guards

    def _run_from_replay(self, stop) -> None:  # noqa: ANN001
        self.batches.open()
        heartbeat = Heartbeat.from_config(self.cluster.sockets)
        window_started, window_transitions = time.perf_counter(), 0
        while not stop.is_set():
            waited = time.perf_counter()
            received = self.batches.receive(timeout_ms=100)
            self.m_wait.inc(time.perf_counter() - waited)
            if received is None:
                if heartbeat.expired():
                    log.warning("no batch for %.0f s: reconnecting to the replay at %s",
                                heartbeat.interval_s * heartbeat.max_liveness, self.cluster.batches)
                    self.batches.open()
                    heartbeat.beat()
                self._publish_if_due()
                continue
            heartbeat.beat()
            batch, first_use = received
            self._update(batch, first_use)
            window_transitions += batch.n_transitions
            elapsed = time.perf_counter() - window_started
            if elapsed >= 5.0:
                self.m_rate.set(window_transitions / elapsed)
                window_started, window_transitions = time.perf_counter(), 0

    def _run_synchronous(self, stop) -> None:  # noqa: ANN001
        """Step envs here and train on each batch as it comes (CA2C's classical form): the serial
        trainer's loop (LocalRounds) with one worker, whose policy takes every update's weights."""
        policy = ActorPolicy(self.obs_shape, self.n_uvs, self.action_dims, self.algo)
        policy.load_weights(*self.latest)
        worker = RolloutWorker(self.run_spec.make_envs(self.algo.sequences_per_batch, copy=False), policy,
                               self.algo.unroll_length, seed=self.train.seed)

        def update(batch: TrajectoryBatch, first_use: bool) -> dict[str, float]:
            self._update(batch, first_use)
            policy.load_weights(self.learner.weight_version, self.learner.weights())
            return {}

        rounds = LocalRounds([worker], replay_for(self.algo), self._collected, update)
        while not stop.is_set():
            rounds.run_round()

    def _collected(self, batch: TrajectoryBatch, finished: list[FinishedEpisode]) -> None:
        self.env_steps += batch.n_transitions
        self.m_env_steps.inc(batch.n_transitions)
        self._record_episodes(finished)

    def _record_episodes(self, finished: list[FinishedEpisode]) -> None:
        self.tracker.add(finished)
        for episode in finished:
            self.m_episodes.inc()
            for name, gauge in self.m_episode.items():
                gauge.set(getattr(episode, name) * catalogue.EPISODE_GAUGE_SCALE.get(name, 1.0))

    def _update(self, batch: TrajectoryBatch, first_use: bool = True) -> None:
        started = time.perf_counter()
        skipped = self.learner.skipped_updates
        if first_use:  # the run's progress for lr_schedule: env steps learned from, over the budget
            self.fresh_transitions += batch.n_transitions
        self.learner.set_progress(self.fresh_transitions / self.train.total_env_steps)
        stats = stats_to_dict(self.learner.update(batch, first_use=first_use))
        self.m_update_s.inc(time.perf_counter() - started)
        if self.learner.skipped_updates > skipped:
            self.m_skipped.inc()
            self.warnings.warning("skipped", "skipped an update: loss %s, gradient norm %s (not finite)",
                                    stats.get("total_loss"), stats.get("grad_norm"))
            return
        self.m_updates.inc()
        self.m_transitions.inc(batch.n_transitions)
        for lag in self.learner.weight_version - batch.weight_version:
            self.m_lag.observe(float(lag))
        for term in LOSS_TERMS:
            if term in stats:
                self.m_loss.labels(term=term).set(stats[term])
        for name, value in stats.items():
            self.m_stats.labels(stat=name).set(value)
        self._publish_if_due()
        if self.learner.updates - self.last_checkpoint_update >= self.train.checkpoint_every_updates:
            self.checkpoint()

    def checkpoint(self) -> Path:
        path = save_training_checkpoint(self.run_dir / "checkpoints", self.learner, env_steps=self.env_steps,
                                        episodes=self.tracker.episodes, scene=self.scene.name,
                                        fresh_transitions=self.fresh_transitions)
        self.last_checkpoint_update = self.learner.updates
        self.m_checkpoints.inc()
        log.info("checkpoint %s (update %d, weight version %d)", path, self.learner.updates,
                 self.learner.weight_version)
        return path
