"""The summary.json of a training run, one vocabulary for ``dvc-train`` and ``dvc-cluster up``: both
write at least :data:`SUMMARY_KEYS` with the same meaning (the cluster adds its transport, restarts
and per-process figures)."""

from __future__ import annotations

from typing import Any

SUMMARY_KEYS = ("algo", "scene", "run_dir", "env_steps", "updates", "episodes", "weight_version", "wall_s",
                "stopped_by", "checkpoint", "evaluation")
"""``stopped_by``: "budget", the signal's name ("SIGINT", "SIGTERM") or "failed" (the cluster gave up on a
process). ``checkpoint``: the run's latest.pth (None if it wrote none). ``evaluation``: see
:func:`evaluation_record`; its mean metrics also appear at the top level."""


def evaluation_record(metrics: dict[str, float], episodes: int) -> dict[str, Any]:
    """``summary["evaluation"]``: how many episodes, that actions were sampled (not the argmax), and
    their mean metrics; empty when the run did not evaluate."""
    return {"episodes": episodes, "greedy": False, **metrics} if metrics else {}
