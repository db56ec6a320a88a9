"""Actors and learner in one process (the serial mode of STYLE.md): the same RolloutWorker, RER and
Learner the distributed services use, called in turn. This is how the algorithms are tested and debugged
without a cluster, and what ``dvc-train`` runs."""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from disastervc.common.algos.batch import TrajectoryBatch
from disastervc.common.algos.learner import Learner
from disastervc.common.algos.policy import ActorPolicy
from disastervc.common.sim.batched import FinishedEpisode
from disastervc.common.training.checkpoint import resume_training, save_training_checkpoint
from disastervc.common.training.config import TrainConfig
from disastervc.common.training.episodes import EpisodeTracker
from disastervc.common.training.learned_policies import evaluate_actor_policy
from disastervc.common.training.local_rounds import LocalRounds, replay_for
from disastervc.common.training.progress import Progress, ProgressLines
from disastervc.common.training.rollout import RolloutWorker
from disastervc.common.training.run_spec import ResolvedRun
from disastervc.common.training.scalars import ScalarWriter, stats_to_dict
from disastervc.common.training.summary import evaluation_record

log = logging.getLogger(__name__)


class StopRequest(Protocol):
    """Set when the run is asked to stop early (``disastervc.services.runtime.StopSignal``)."""

    signal_name: str | None

    def is_set(self) -> bool: ...


@dataclass
class TrainSummary:
    """What a finished run reports (also written as run_dir/summary.json)."""

    env_steps: int
    updates: int
    episodes: int
    weight_version: int
    wall_s: float
    evaluation: dict[str, float]
    training_episodes: dict[str, float]
    stopped_by: str = "budget"
    """"budget" when the env-step budget was reached, else the signal that stopped the run (SIGINT...)."""
    algo: str = ""
    scene: str = ""
    run_dir: str = ""
    checkpoint: str | None = None
    eval_episodes: int = 0
    evaluation_greedy: dict[str, float] = field(default_factory=dict)
    """The same evaluation episodes with the most likely actions."""

    def to_dict(self) -> dict[str, Any]:
        """The keys of ``disastervc.common.training.summary.SUMMARY_KEYS`` (as dvc-cluster up writes
        them), the evaluation's metrics at the top level too, and the recent training episodes' means."""
        return {"algo": self.algo, "scene": self.scene, "run_dir": self.run_dir, "env_steps": self.env_steps,
                "updates": self.updates, "episodes": self.episodes, "weight_version": self.weight_version,
                "wall_s": self.wall_s, "stopped_by": self.stopped_by, "checkpoint": self.checkpoint,
                **self.evaluation, "evaluation": evaluation_record(self.evaluation, self.eval_episodes),
                "evaluation_greedy": evaluation_record(self.evaluation_greedy, self.eval_episodes, greedy=True),
                "training_episodes": self.training_episodes}


class SerialTrainer:
    """Runs ``TrainConfig`` to its env-step budget, with checkpoints, TensorBoard and progress."""

    def __init__(self, config: TrainConfig, show_progress: bool | ProgressLines = True) -> None:
        """``show_progress``: a bar, none, or labelled lines (:class:`ProgressLines`)."""
        self.config = config
        self.run_dir = Path(config.run_dir)
        self.spec = ResolvedRun.resolve(config)
        self.scene, self.algo, env = self.spec.scene, self.spec.algo, self.spec.env
        torch.manual_seed(config.seed)
        np.random.seed(config.seed % (2**32))
        self.workers = []
        for index in range(config.actors):
            policy = ActorPolicy(env.obs_shape, env.n_uvs, env.action_dims, self.algo, device="cpu")
            self.workers.append(RolloutWorker(self.spec.make_envs(self.spec.envs_per_actor, copy=False), policy,
                                              self.algo.unroll_length, seed=config.seed * 1000 + index))
        self.learner = Learner(self.algo, env.obs_shape, env.n_uvs, env.action_dims, device=config.device)
        self.replay = replay_for(self.algo)
        self.rounds = LocalRounds(self.workers, self.replay, self._collected, self._update)
        self.tracker = EpisodeTracker()
        self.env_steps = 0
        self.show_progress = show_progress
        if config.resume:
            self._resume()
        self._broadcast(*self.learner.publish_weights())

    def _resume(self) -> None:
        resumed = resume_training(self.run_dir / "checkpoints", self.learner, map_location=self.config.device)
        if resumed is None:  # asked for explicitly, unlike a restarted learner service's resume
            raise FileNotFoundError(f"--resume: no checkpoint in {self.run_dir / 'checkpoints'}")
        self.env_steps = resumed.env_steps
        self.tracker.episodes = resumed.episodes
        log.info("resumed from %s at update %d, %d env steps", resumed.path, self.learner.updates, self.env_steps)

    def _broadcast(self, version: int, weights: dict[str, np.ndarray]) -> None:
        for worker in self.workers:
            worker.policy.load_weights(version, weights)

    def checkpoint(self) -> Path:
        return save_training_checkpoint(self.run_dir / "checkpoints", self.learner, env_steps=self.env_steps,
                                        episodes=self.tracker.episodes, scene=self.scene.name,
                                        train_config=json.dumps(self.config.to_dict()))

    def run(self, stop: StopRequest | None = None) -> TrainSummary:
        """Train to the budget or until ``stop`` is set; either way checkpoint, evaluate (a
        KeyboardInterrupt during the evaluation skips it) and write summary.json."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "config.json").write_text(json.dumps(self.spec.config_record(), indent=1) + "\n")
        started = time.perf_counter()
        with ScalarWriter(self.run_dir / "tb") as scalars, Progress(
                self.config.total_env_steps, initial=self.env_steps, enabled=bool(self.show_progress),
                lines=self.show_progress if isinstance(self.show_progress, ProgressLines) else None) as progress:
            cut_short = self._train_until(stop, scalars, progress)
            stopped_by = (stop.signal_name or "signal") if stop is not None and stop.is_set() else "budget"
            log.info("%s at %d env steps: checkpoint %s", stopped_by, self.env_steps, self._final_checkpoint())
            latest = self.run_dir.resolve() / "checkpoints" / "latest.pth"
            try:
                evaluation, greedy = ({}, {}) if cut_short else (self._evaluate(), self._evaluate(greedy=True))
            except KeyboardInterrupt:
                log.warning("evaluation interrupted: summary.json has none")
                evaluation, greedy = {}, {}
            scalars.add_many("eval", evaluation, self.env_steps)
            scalars.add_many("eval_greedy", greedy, self.env_steps)
        summary = TrainSummary(env_steps=self.env_steps, updates=self.learner.updates,
                               episodes=self.tracker.episodes, weight_version=self.workers[0].policy.version,
                               wall_s=time.perf_counter() - started, evaluation=evaluation,
                               training_episodes=self.tracker.means(), stopped_by=stopped_by,
                               algo=self.config.algo, scene=self.config.scene, run_dir=str(self.run_dir.resolve()),
                               checkpoint=str(latest), eval_episodes=self.config.eval_episodes,
                               evaluation_greedy=greedy)
        (self.run_dir / "summary.json").write_text(json.dumps(summary.to_dict(), indent=1) + "\n")
        return summary

    def _final_checkpoint(self) -> Path:
        try:
            return self.checkpoint()
        except KeyboardInterrupt:  # a second signal while it was written: stopping must not lose it
            log.warning("signal during the final checkpoint: writing it again")
            return self.checkpoint()

    def _train_until(self, stop: StopRequest | None, scalars: ScalarWriter, progress: Progress) -> bool:
        """Rounds until the budget or ``stop``, with scalars, progress and periodic checkpoints. Returns
        True when a second signal (a KeyboardInterrupt once ``stop`` is set) cut a round short: the run
        then stops at once, without evaluating."""
        last_checkpoint = self.learner.updates
        try:
            while self.env_steps < self.config.total_env_steps and not (stop is not None and stop.is_set()):
                stats = self.train_round()
                scalars.add_many("learner", stats, self.env_steps)
                scalars.add_many("episode", self.tracker.means(), self.env_steps)
                progress.update(self.env_steps, self.learner.updates, self.tracker.episodes, self.tracker.means())
                if self.learner.updates - last_checkpoint >= self.config.checkpoint_every_updates:
                    self.checkpoint()
                    last_checkpoint = self.learner.updates
        except KeyboardInterrupt:
            if stop is None or not stop.is_set():
                raise  # an interrupt nobody asked to handle (no StopSignal installed)
            log.warning("second signal: stopping within the round, without the evaluation")
            return True
        return False

    def train_round(self) -> dict[str, float]:
        """Each worker unrolls once into the RER, the learner trains on what it serves
        (:class:`~disastervc.common.training.local_rounds.LocalRounds`); the last update's stats."""
        return self.rounds.run_round()

    def _collected(self, batch: TrajectoryBatch, finished: list[FinishedEpisode]) -> None:
        self.env_steps += batch.n_transitions
        self.tracker.add(finished)

    def _update(self, batch: TrajectoryBatch, first_use: bool) -> dict[str, float]:
        self.learner.set_progress(self.env_steps / self.config.total_env_steps)
        stats = stats_to_dict(self.learner.update(batch, first_use=first_use))
        if self.learner.should_publish():
            self._broadcast(*self.learner.publish_weights())
        return stats

    def _evaluate(self, greedy: bool = False) -> dict[str, float]:
        """Mean metrics of the evaluation episodes, sampled with each episode's seed (see
        disastervc.common.training.learned_policies) or ``greedy``."""
        if self.config.eval_episodes == 0:
            return {}
        return evaluate_actor_policy(self.workers[0].policy, self.scene, self.config.eval_episodes,
                                     self.config.sim_params, seed=self.config.seed, greedy=greedy,
                                     algo=self.config.algo).means()
