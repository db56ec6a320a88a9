"""Where the trainers' evaluation lived; the one evaluation protocol is now
:func:`disastervc.common.evaluation.evaluate.evaluate` (a trainer's policy goes through
:func:`disastervc.common.training.learned_policies.evaluate_actor_policy`). Only the name below is left,
for the coordinator's curves, until they import it from there."""

from disastervc.common.evaluation.evaluate import MEAN_NAMES as EVAL_METRICS

__all__ = ["EVAL_METRICS"]
