"""Reading the processes' /metrics endpoints: the coordinator's view of a run comes from the same
Prometheus text a monitoring system would scrape."""

from __future__ import annotations

import urllib.error
import urllib.request
from dataclasses import dataclass, field

from prometheus_client.parser import text_string_to_metric_families

Samples = dict[str, list[tuple[dict[str, str], float]]]
EPISODE_GAUGES = {"zeta": "dvc_episode_zeta_ratio", "sigma": "dvc_episode_sigma_ratio",
                  "kappa": "dvc_episode_kappa_ratio", "xi": "dvc_episode_xi"}


def scrape_text(host: str, port: int, timeout_s: float = 2.0) -> str | None:
    """The Prometheus text of http://host:port/metrics, or None if the endpoint does not answer."""
    try:
        with urllib.request.urlopen(f"http://{host}:{port}/metrics", timeout=timeout_s) as response:
            return response.read().decode("utf-8")
    except (urllib.error.URLError, OSError, TimeoutError):
        return None


def parse_samples(text: str) -> Samples:
    """Sample name -> [(labels, value)] (a counter ``x_total`` appears under that full name)."""
    samples: Samples = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            samples.setdefault(sample.name, []).append((dict(sample.labels), float(sample.value)))
    return samples


def total(samples: Samples | None, name: str, **labels: str) -> float:
    """Sum of a sample over the series whose labels include ``labels``."""
    if not samples:
        return 0.0
    return sum(value for got, value in samples.get(name, ()) if all(got.get(k) == v for k, v in labels.items()))


@dataclass
class MonotonicTotal:
    """A counter summed over processes that survives their restarts (a restarted process counts from 0)."""

    last: dict[str, float] = field(default_factory=dict)
    value: float = 0.0

    def observe(self, process: str, reading: float) -> None:
        previous = self.last.get(process, 0.0)
        self.value += reading - previous if reading >= previous else reading
        self.last[process] = reading


@dataclass
class ClusterView:
    """Totals across processes, kept up to date by ``update`` from one scrape per process."""

    counters: dict[str, MonotonicTotal] = field(default_factory=dict)
    latest_episode: dict[str, float] = field(default_factory=dict)
    weight_version: int = 0

    COUNTERS = ("dvc_env_steps_total", "dvc_episodes_total", "dvc_trajectory_batches_sent_total",
                "dvc_trajectory_batches_received_total", "dvc_messages_rejected_total",
                "dvc_trajectory_batches_dropped_total", "dvc_replay_batches_dropped_total",
                "dvc_replay_batches_served_total", "dvc_learner_updates_total", "dvc_learner_transitions_total")

    def update(self, process: str, samples: Samples | None) -> dict[str, float] | None:
        """Fold in one scrape of ``process``; returns that process's latest episode metrics when it
        finished an episode since its previous scrape (None otherwise)."""
        if samples is None:
            return None
        episodes_counter = self.counters.get("dvc_episodes_total")
        episodes_before = episodes_counter.last.get(process) if episodes_counter else None
        for name in self.COUNTERS:
            self.counters.setdefault(name, MonotonicTotal()).observe(process, total(samples, name))
        if "dvc_learner_weight_version" in samples:
            self.weight_version = int(total(samples, "dvc_learner_weight_version"))
        episodes = total(samples, "dvc_episodes_total")
        if episodes <= 0 or episodes == episodes_before:
            return None
        report = {key: total(samples, name) for key, name in EPISODE_GAUGES.items() if name in samples}
        self.latest_episode.update(report)
        return report

    def count(self, name: str) -> int:
        counter = self.counters.get(name)
        return int(counter.value) if counter else 0
