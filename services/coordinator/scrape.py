"""Reading the processes' /metrics endpoints: the coordinator's view of a run comes from the same
Prometheus text a monitoring system would scrape."""

from __future__ import annotations

import urllib.error
import urllib.request
from dataclasses import dataclass, field

from prometheus_client.parser import text_string_to_metric_families

from disastervc.common.telemetry import metrics as catalogue

Samples = dict[str, list[tuple[dict[str, str], float]]]
UNSENT_AT_STOP = "unsent_at_stop"
"""Batches an actor made but did not send because the stop came first (dropped, reason "stopped")."""
EPISODE_GAUGES = {name: spec.name for name, spec in catalogue.EPISODE_METRICS.items()}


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
    held: dict[str, float] = field(default_factory=dict)
    """Batches each replay held at its last scrape."""
    lost_held: float = 0.0
    """Batches held by a replay that then restarted (as of its last scrape before): lost with it."""

    COUNTERS = tuple(spec.name for spec in (
        catalogue.ENV_STEPS, catalogue.EPISODES, catalogue.TRAJECTORIES_SENT, catalogue.TRAJECTORIES_RECEIVED,
        catalogue.TRAJECTORIES_REJECTED, catalogue.TRAJECTORIES_IN_FLIGHT_AT_STOP, catalogue.MESSAGES_REJECTED,
        catalogue.TRAJECTORIES_DROPPED, catalogue.REPLAY_BATCHES_DROPPED, catalogue.REPLAY_BATCHES_SERVED,
        catalogue.LEARNER_UPDATES, catalogue.LEARNER_TRANSITIONS))
    LABELLED_COUNTERS = {UNSENT_AT_STOP: (catalogue.TRAJECTORIES_DROPPED.name, {"reason": "stopped"})}
    """Totals of one labelled series, under their own key."""

    def update(self, process: str, samples: Samples | None) -> dict[str, float] | None:
        """Fold in one scrape of ``process``; returns that process's latest episode metrics when it
        finished an episode since its previous scrape (None otherwise)."""
        if samples is None:
            return None
        episodes_counter = self.counters.get(catalogue.EPISODES.name)
        episodes_before = episodes_counter.last.get(process) if episodes_counter else None
        self._count_lost_held(process, samples)
        for name in self.COUNTERS:
            self.counters.setdefault(name, MonotonicTotal()).observe(process, total(samples, name))
        for key, (name, labels) in self.LABELLED_COUNTERS.items():
            self.counters.setdefault(key, MonotonicTotal()).observe(process, total(samples, name, **labels))
        if catalogue.LEARNER_WEIGHT_VERSION.name in samples:
            self.weight_version = int(total(samples, catalogue.LEARNER_WEIGHT_VERSION.name))
        episodes = total(samples, catalogue.EPISODES.name)
        if episodes <= 0 or episodes == episodes_before:
            return None
        report = {key: total(samples, name) / catalogue.EPISODE_GAUGE_SCALE.get(key, 1.0)
                  for key, name in EPISODE_GAUGES.items() if name in samples}
        self.latest_episode.update(report)
        return report

    def _count_lost_held(self, process: str, samples: Samples) -> None:
        """A replay whose received count went down was restarted: what it held at the scrape before is lost."""
        if catalogue.REPLAY_OCCUPANCY.name not in samples:
            return
        received = self.counters.get(catalogue.TRAJECTORIES_RECEIVED.name)
        before = received.last.get(process) if received else None
        if before is not None and total(samples, catalogue.TRAJECTORIES_RECEIVED.name) < before:
            self.lost_held += self.held.get(process, 0.0)
        self.held[process] = total(samples, catalogue.REPLAY_OCCUPANCY.name)

    def count(self, name: str) -> int:
        counter = self.counters.get(name)
        return int(counter.value) if counter else 0

    def transport(self) -> dict[str, int]:
        """The summary's account of trajectory batches (the keys of
        :data:`~disastervc.common.training.summary.TRANSPORT_KEYS`): every batch an actor sent was taken
        into the RER, refused, in flight at the stop (it reached the replay while it stopped) or lost."""
        sent = self.count(catalogue.TRAJECTORIES_SENT.name)
        received = self.count(catalogue.TRAJECTORIES_RECEIVED.name)
        rejected = self.count(catalogue.TRAJECTORIES_REJECTED.name)
        in_flight = self.count(catalogue.TRAJECTORIES_IN_FLIGHT_AT_STOP.name)
        return {"trajectory_batches_sent": sent, "trajectory_batches_received": received,
                "trajectory_batches_rejected": rejected, "batches_in_flight_at_stop": in_flight,
                "batches_unsent_at_stop": self.count(UNSENT_AT_STOP),
                "batches_lost": max(sent - received - rejected - in_flight, 0),
                "replay_batches_lost_held": int(self.lost_held),
                "replay_batches_held_at_stop": int(sum(self.held.values()))}
