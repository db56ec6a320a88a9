"""TensorBoard curves of a cluster run, as ``dvc-train`` writes them: on the env-step axis, the
finished episodes' metrics (``episode/zeta`` ...), the learner's loss terms beside them (``loss/...``,
from its /metrics), and the final evaluation (``eval/zeta`` ...).

The coordinator writes them into RUN_DIR/tb/ next to the learner's own event files (``learner/*`` on
its update axis), so ``tensorboard --logdir runs/`` shows one run with all of them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from disastervc.common.training.evaluation import EVAL_METRICS
from disastervc.common.training.scalars import ScalarWriter
from disastervc.services.coordinator.scrape import parse_samples

LOSS_METRIC = "dvc_learner_loss"


def episode_means(reports: dict[str, dict[str, float]]) -> dict[str, float]:
    """The mean of each metric over the processes that finished an episode since the last scrape."""
    names = sorted({name for report in reports.values() for name in report})
    return {name: sum(r[name] for r in reports.values() if name in r) / sum(name in r for r in reports.values())
            for name in names}


def loss_terms(learner_metrics_text: str | None) -> dict[str, float]:
    """The learner's latest loss terms (its ``dvc_learner_loss{term=...}`` gauges)."""
    if not learner_metrics_text:
        return {}
    samples = parse_samples(learner_metrics_text).get(LOSS_METRIC, [])
    return {labels["term"]: value for labels, value in samples if "term" in labels}


class ClusterCurves:
    """``add`` once per scrape while the run goes; ``add_evaluation`` once at the end."""

    def __init__(self, tb_folder: Path) -> None:
        self.tb_folder = tb_folder
        self._scalars = ScalarWriter(tb_folder)
        self._last_loss_step = -1

    def add(self, env_steps: int, reports: dict[str, dict[str, float]], learner_metrics_text: str | None) -> None:
        self._scalars.add_many("episode", episode_means(reports), env_steps)
        if env_steps > self._last_loss_step:  # the same losses again while no env step was taken
            self._scalars.add_many("loss", loss_terms(learner_metrics_text), env_steps)
            self._last_loss_step = env_steps

    def close(self) -> None:
        self._scalars.close()

    def __enter__(self) -> ClusterCurves:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def add_evaluation(tb_folder: Path, summary: dict[str, Any]) -> None:
    """The final evaluation's metrics at the run's last env step (none if it did not evaluate)."""
    evaluation = {name: float(summary[name]) for name in EVAL_METRICS if name in summary}
    if evaluation:
        with ScalarWriter(tb_folder) as scalars:
            scalars.add_many("eval", evaluation, int(summary["env_steps"]))
