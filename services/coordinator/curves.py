"""TensorBoard curves of a cluster run, as ``dvc-train`` writes them and under the same tags, all on the
env-step axis: the finished episodes' metrics (``episode/zeta`` ...: the mean of the latest
:data:`EPISODE_WINDOW` episodes reported, as dvc-train averages its latest 20), the learner's statistics
of its newest update beside them (``learner/total_loss``, ``learner/grad_norm`` ..., from its /metrics)
and the final evaluation (``eval/zeta`` ...).

The coordinator is the only process that knows the run's env steps, so it writes them all into RUN_DIR/tb/
(the learner writes no event files), and ``tensorboard --logdir runs/`` shows one run with all of them.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

from disastervc.common.evaluation.evaluate import MEAN_NAMES as EVAL_METRICS
from disastervc.common.telemetry.metrics import LEARNER_UPDATE_STAT, LEARNER_UPDATES
from disastervc.common.training.scalars import ScalarWriter
from disastervc.services.coordinator.scrape import parse_samples, total

EPISODE_WINDOW = 20
"""Episode reports the ``episode/...`` curves average over (dvc-train's EpisodeTracker window)."""


def window_means(reports: deque[dict[str, float]]) -> dict[str, float]:
    """The mean of each metric over the reports that carry it."""
    names = sorted({name for report in reports for name in report})
    return {name: sum(r[name] for r in reports if name in r) / sum(name in r for r in reports) for name in names}


def learner_stats(learner_metrics_text: str | None) -> tuple[int, dict[str, float]]:
    """The learner's update count and the statistics of its newest update (``dvc_learner_update_stat``)."""
    if not learner_metrics_text:
        return 0, {}
    samples = parse_samples(learner_metrics_text)
    stats = {labels["stat"]: value for labels, value in samples.get(LEARNER_UPDATE_STAT.name, []) if "stat" in labels}
    return int(total(samples, LEARNER_UPDATES.name)), stats


class ClusterCurves:
    """``add`` once per scrape while the run goes; ``add_evaluation`` once at the end."""

    def __init__(self, tb_folder: Path) -> None:
        self.tb_folder = tb_folder
        self._scalars = ScalarWriter(tb_folder)
        self._recent: deque[dict[str, float]] = deque(maxlen=EPISODE_WINDOW)
        self._last_updates = 0
        self._last_learner_step = -1

    def add(self, env_steps: int, reports: dict[str, dict[str, float]], learner_metrics_text: str | None) -> None:
        """One scrape: ``reports`` are the episodes finished since the previous one (one per process)."""
        if reports:
            self._recent.extend(reports.values())
            self._scalars.add_many("episode", window_means(self._recent), env_steps)
        updates, stats = learner_stats(learner_metrics_text)
        # only a new update's statistics, once per env step (a restarted learner counts on from its checkpoint)
        if stats and updates != self._last_updates and env_steps > self._last_learner_step:
            self._scalars.add_many("learner", stats, env_steps)
            self._last_updates, self._last_learner_step = updates, env_steps

    def recent_means(self) -> dict[str, float]:
        """The ``episode/...`` values last written: means of the latest episode reports (empty before one)."""
        return window_means(self._recent)

    def close(self) -> None:
        self._scalars.close()

    def __enter__(self) -> ClusterCurves:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def add_evaluation(tb_folder: Path, summary: dict[str, Any]) -> None:
    """The final evaluation's metrics at the run's last env step, sampled (``eval/``) and greedy
    (``eval_greedy/``); none if it did not evaluate."""
    evaluation = {name: float(summary[name]) for name in EVAL_METRICS if name in summary}
    greedy = {name: float(value) for name, value in summary.get("evaluation_greedy", {}).items()
              if name in EVAL_METRICS}
    if evaluation or greedy:
        with ScalarWriter(tb_folder) as scalars:
            scalars.add_many("eval", evaluation, int(summary["env_steps"]))
            scalars.add_many("eval_greedy", greedy, int(summary["env_steps"]))

