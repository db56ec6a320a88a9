"""Evaluating policies on DisasterSim (section 6.2's protocol): the episode loop, the policy registry
and reports."""

from disastervc.common.evaluation.evaluate import (
    DEFAULT_EPISODES,
    METRIC_NAMES,
    EpisodeResult,
    EvalResult,
    MetricSummary,
    Policy,
    PolicyFactory,
    evaluate,
    run_episode,
)
from disastervc.common.evaluation.registry import (
    POLICY_FACTORIES,
    PolicyBuilder,
    PolicyError,
    RegisteredPolicy,
    make_policy_factory,
    register_policy,
)
from disastervc.common.evaluation.report import markdown_table, metrics_table, write_json

__all__ = [
    "DEFAULT_EPISODES", "METRIC_NAMES", "POLICY_FACTORIES", "EpisodeResult", "EvalResult", "MetricSummary",
    "Policy", "PolicyBuilder", "PolicyError", "PolicyFactory", "RegisteredPolicy", "evaluate",
    "make_policy_factory", "markdown_table", "metrics_table", "register_policy", "run_episode", "write_json",
]
