"""The summary.json of a training run, one vocabulary for ``dvc-train`` and ``dvc-cluster up``: both
write at least :data:`SUMMARY_KEYS` with the same meaning (the cluster adds :data:`TRANSPORT_KEYS`,
restarts and per-process figures, all as the processes ended)."""

from __future__ import annotations

from typing import Any

SUMMARY_KEYS = ("algo", "scene", "run_dir", "env_steps", "updates", "episodes", "weight_version", "wall_s",
                "stopped_by", "checkpoint", "evaluation", "evaluation_greedy", "training_episodes")
"""``stopped_by``: "budget", the signal's name ("SIGINT", "SIGTERM") or "failed" (the cluster gave up on a
process). ``checkpoint``: the run's latest.pth (None if it wrote none). ``evaluation``: see
:func:`evaluation_record`, with sampled actions; its mean metrics also appear at the top level.
``evaluation_greedy``: the same episodes with each UV's most likely move (the paper does not say which
it reports; a trained policy can score very differently under the two). ``training_episodes``: the means of
the latest finished training episodes (dvc-train: its last 20; dvc-cluster up: the last 20 episode reports
of its processes), as in the last ``episode/...`` TensorBoard point."""


TRANSPORT_KEYS = ("trajectory_batches_sent", "trajectory_batches_received", "trajectory_batches_rejected",
                  "batches_in_flight_at_stop", "batches_unsent_at_stop", "batches_lost", "replay_batches_lost_held",
                  "replay_batches_held_at_stop")
"""``dvc-cluster up``'s account of trajectory batches, counted when every process has ended. Each batch an
actor sent was ``_received`` (taken into the RER), ``_rejected`` (refused by the replay's checks), in flight
at the stop (it reached the replay while the run stopped: counted, not stored) or lost (never arrived: with
a replay that crashed, or still queued when an actor's stop_flush_s ran out): ``sent = received + rejected
+ in_flight_at_stop + lost``. ``batches_unsent_at_stop``: made by an actor that was stopped before it could
send them (not among the sent). ``replay_batches_lost_held``: batches a replay held when it was restarted,
lost with it; ``replay_batches_held_at_stop``: those the RER held at the end, not yet used b_K times."""


def evaluation_record(metrics: dict[str, float], episodes: int, greedy: bool = False) -> dict[str, Any]:
    """``summary["evaluation"]`` (sampled actions) or ``summary["evaluation_greedy"]`` (``greedy``: the
    argmax): how many episodes, which actions, and their mean metrics; empty when the run did not evaluate."""
    return {"episodes": episodes, "greedy": greedy, **metrics} if metrics else {}
