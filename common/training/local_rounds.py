"""Rollout workers and one learner in one process, through the RER: the loop that the serial trainer
and the learner service's synchronous mode (CA2C's classical form) share.

Each round, every worker unrolls once and its batch goes into the RER (section 4.1.1); before a batch
is added to a full RER, the learner updates on what the RER serves (the batch at the indicator m,
which then scrolls to (m + 1) mod b_M) until a slot frees, i.e. until a batch retires at its b_K-th
use. So, as in the distributed form, the RER holds up to b_M batches, every batch is used exactly b_K
times (none is evicted unserved) and the learner makes b_K updates per batch on average; the first b_M
batches only fill it. Without RER (b_M = b_K = 1) every batch is used once, right after it is collected.

The owner says what a collected batch and an update mean to it (counters, metrics, progress, weights
to the workers' policies) through the two callbacks, so the serial trainer and the learner service
keep their own bookkeeping around one loop.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from disastervc.common.algos.batch import TrajectoryBatch
from disastervc.common.algos.config import AlgoConfig
from disastervc.common.algos.rer import RepetitiveReplay
from disastervc.common.sim.batched import FinishedEpisode
from disastervc.common.training.rollout import RolloutWorker

Collected = Callable[[TrajectoryBatch, list[FinishedEpisode]], None]
"""Called with each batch a worker collected and the episodes that finished in it, before it is stored."""
Update = Callable[[TrajectoryBatch, bool], dict[str, float]]
"""One learner update on a batch the RER served and whether this is its first use; returns its stats."""


def replay_for(config: AlgoConfig) -> RepetitiveReplay[TrajectoryBatch]:
    """RER with b_M batches of b_K uses (section 4.1.1); without RER a one-slot, one-use queue."""
    return RepetitiveReplay(capacity=config.b_M, max_uses=config.b_K)


class LocalRounds:
    """``workers`` feeding ``replay``; ``update`` trains on what it serves (module docstring)."""

    def __init__(self, workers: Sequence[RolloutWorker], replay: RepetitiveReplay[TrajectoryBatch],
                 collected: Collected, update: Update) -> None:
        self.workers = list(workers)
        self.replay = replay
        self.collected = collected
        self.update = update

    def run_round(self) -> dict[str, float]:
        """Each worker in turn unrolls once; returns the last update's stats ({} while the RER fills)."""
        stats: dict[str, float] = {}
        for worker in self.workers:
            batch, finished, _ = worker.collect()
            self.collected(batch, finished)
            while self.replay.occupancy >= self.replay.capacity:
                stats = self._update_from_replay()
            self.replay.add(batch, batch.n_transitions)
        if self.replay.capacity == 1:  # no RER: use the batch now, not one worker later
            stats = self._update_from_replay()
        return stats

    def _update_from_replay(self) -> dict[str, float]:
        first_use = self.replay.peek_uses() == 0
        item = self.replay.sample()
        assert item is not None, "the learner only samples a non-empty RER"
        return self.update(item, first_use)
