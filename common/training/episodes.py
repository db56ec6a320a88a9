"""Statistics of finished episodes, shared by the trainer's progress bar, TensorBoard and summaries."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from disastervc.common.sim.batched import FinishedEpisode
from disastervc.common.sim.core import EPISODE_METRIC_NAMES


@dataclass
class EpisodeTracker:
    """Counts finished episodes and keeps the means of the latest ``window`` of them."""

    window: int = 20
    episodes: int = 0
    _recent: deque = field(default_factory=deque)

    def add(self, finished: list[FinishedEpisode]) -> None:
        for episode in finished:
            self.episodes += 1
            self._recent.append({name: float(getattr(episode, name)) for name in EPISODE_METRIC_NAMES})
            while len(self._recent) > self.window:
                self._recent.popleft()

    def means(self) -> dict[str, float]:
        """Mean of each metric over the recent episodes; empty before the first episode ends."""
        if not self._recent:
            return {}
        names = set().union(*self._recent)
        return {name: float(np.mean([e[name] for e in self._recent if name in e])) for name in sorted(names)}
