"""Prometheus metrics for DisasterVC processes, over prometheus_client.

Each process builds one :class:`MetricsRegistry` (a private ``CollectorRegistry``, so tests and
several services in one process never clash on the global one) and creates its metrics from the
catalogue below, so a metric has one name, one help text and one label set across the project.
Conventions: names start with ``dvc_``; counters end in ``_total`` (exactly once on the wire);
quantities are in base units (seconds, bytes, joules, ratios 0..1), never ms, kB or kJ. Which
process a sample came from is a target label set by file_sd (:func:`write_file_sd`), not a
metric label.
"""

from __future__ import annotations

import json
import os
import re
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from socketserver import ThreadingMixIn
from typing import Any, Generic, Literal, TypeVar, cast, overload
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, ProcessCollector, make_wsgi_app

MetricKind = Literal["counter", "gauge", "histogram"]
Metric = Counter | Gauge | Histogram
MetricT = TypeVar("MetricT", Counter, Gauge, Histogram)

_NAME = re.compile(r"^dvc_[a-z][a-z0-9_]*[a-z0-9]$")
_LABEL = re.compile(r"^[a-zA-Z_][a-zA-Z0-9_]*$")
_NON_BASE_UNITS = frozenset({
    "ms", "msec", "milliseconds", "us", "microseconds", "ns", "nanoseconds", "minutes", "hours", "days",
    "kb", "mb", "gb", "kib", "mib", "gib", "kilobytes", "megabytes", "gigabytes", "kbit", "mbit", "megabits",
    "kj", "kilojoules", "percent", "pct", "km", "kilometers", "kmh",
})


@dataclass(frozen=True)
class MetricSpec(Generic[MetricT]):
    """One catalogue entry: what the metric is, for :meth:`MetricsRegistry.create`, which returns a
    ``MetricT`` (a ``MetricSpec[Counter]`` gives a Counter)."""

    name: str
    kind: MetricKind
    doc: str
    labels: tuple[str, ...] = ()
    buckets: tuple[float, ...] | None = None


@overload
def _spec(name: str, kind: Literal["counter"], doc: str, labels: tuple[str, ...] = (),
          buckets: None = None) -> MetricSpec[Counter]: ...
@overload
def _spec(name: str, kind: Literal["gauge"], doc: str, labels: tuple[str, ...] = (),
          buckets: None = None) -> MetricSpec[Gauge]: ...
@overload
def _spec(name: str, kind: Literal["histogram"], doc: str, labels: tuple[str, ...] = (),
          buckets: tuple[float, ...] | None = None) -> MetricSpec[Histogram]: ...
def _spec(name: str, kind: MetricKind, doc: str, labels: tuple[str, ...] = (),
          buckets: tuple[float, ...] | None = None) -> MetricSpec[Any]:
    """A catalogue entry whose type says which metric :meth:`MetricsRegistry.create` returns for it."""
    return MetricSpec(name, kind, doc, labels, buckets)


# --- the catalogue: every metric a DisasterVC service exports -------------------------------------
ENV_STEPS = _spec("dvc_env_steps_total", "counter", "Environment slots stepped (one per env per slot).")
EPISODES = _spec("dvc_episodes_total", "counter", "Episodes finished (terminated or truncated).")
EPISODE_ZETA = _spec("dvc_episode_zeta_ratio", "gauge", "Data collection ratio zeta of the last episode.")
EPISODE_SIGMA = _spec("dvc_episode_sigma_ratio", "gauge", "Data dropout ratio sigma of the last episode (eq 5).")
EPISODE_KAPPA = _spec("dvc_episode_kappa_ratio", "gauge", "Energy used ratio kappa of the last episode.")
EPISODE_XI = _spec("dvc_episode_xi", "gauge", "Energy efficiency xi of the last episode, Mbit per kJ (eq 7).")
EPISODE_ENERGY = _spec("dvc_episode_energy_joules", "gauge", "Energy the UVs used in the last episode.")
EPISODE_RETURN = _spec("dvc_episode_return", "gauge", "Undiscounted return of the last episode.")
EPISODE_METRICS = {"zeta": EPISODE_ZETA, "sigma": EPISODE_SIGMA, "kappa": EPISODE_KAPPA, "xi": EPISODE_XI,
                   "energy_kj": EPISODE_ENERGY, "episode_return": EPISODE_RETURN}
"""The gauge of each finished-episode metric (``common.sim.core.EPISODE_METRIC_NAMES``, the names of the
``episode/...`` curves); a gauge holds the metric times its :data:`EPISODE_GAUGE_SCALE`."""
EPISODE_GAUGE_SCALE = {"energy_kj": 1000.0}
"""Gauges in base units: the energy in joules (the episode reports kJ); 1 for the others."""
TRAJECTORIES_SENT = _spec("dvc_trajectory_batches_sent_total", "counter", "Trajectory batches an actor sent.")
TRAJECTORIES_RECEIVED = _spec("dvc_trajectory_batches_received_total", "counter",
                              "Trajectory batches the replay accepted.")
TRAJECTORIES_REJECTED = _spec("dvc_trajectory_batches_rejected_total", "counter",
                              "Trajectory batches refused by decode (reason: ProtocolError.reason).",
                              ("reason",))
TRAJECTORIES_DROPPED = _spec("dvc_trajectory_batches_dropped_total", "counter",
                             "Trajectory batches dropped (reason: hwm at the actor, evicted at the replay).",
                             ("reason",))
TRAJECTORIES_IN_FLIGHT_AT_STOP = _spec(
    "dvc_trajectory_batches_in_flight_at_stop_total", "counter",
    "Trajectory batches that reached the replay after its stop began: checked and counted, not stored "
    "(in flight at the stop, not lost).")
REPLAY_INTAKE = _spec("dvc_replay_intake_batches_total", "counter",
                      "Valid trajectory batches by actor and outcome: accepted into the RER, set_aside (the actor "
                      "was over its share), refused (over its share with one set aside).", ("actor", "outcome"))
MESSAGES_REJECTED = _spec("dvc_messages_rejected_total", "counter",
                          "Messages of any kind refused (reason = ProtocolError.reason or 'invalid').", ("reason",))
REPLAY_STORED = _spec("dvc_replay_stored_sequences", "gauge", "Sequences held in the replay buffer.")
REPLAY_OCCUPANCY = _spec("dvc_replay_occupancy_ratio", "gauge", "Replay buffer fill, stored / capacity.")
REPLAY_USES = _spec("dvc_replay_sequence_uses", "histogram", "Times a sequence was replayed before eviction.",
                    buckets=(1, 2, 3, 4, 5, 6, 8, 10, 15, 20))
LEARNER_UPDATES = _spec("dvc_learner_updates_total", "counter", "Gradient updates the learner made.")
LEARNER_TRANSITIONS = _spec("dvc_learner_transitions_total", "counter", "Transitions (T x B) learned from.")
LEARNER_TRANSITIONS_RATE = _spec("dvc_learner_transitions_per_second", "gauge",
                                 "Transitions consumed per second over the last reporting window.")
LEARNER_LOSS = _spec("dvc_learner_loss", "gauge", "Last value of each loss term.", ("term",))
LEARNER_UPDATE_STAT = _spec("dvc_learner_update_stat", "gauge",
                            "Each statistic of the newest update (LearnerStats: losses, grad_norm, ...).", ("stat",))
POLICY_LAG = _spec("dvc_learner_policy_lag_versions", "histogram",
                   "Learner weight version minus the behaviour weight version of consumed sequences.",
                   buckets=(0, 1, 2, 3, 5, 8, 13, 21, 34, 55))
WEIGHT_VERSION = _spec("dvc_actor_weight_version", "gauge", "Weight version an actor acts with.", ("actor",))
WEIGHTS_PUBLISHED = _spec("dvc_weights_published_total", "counter", "Weight messages the learner published.")
WEIGHT_BROADCAST_LATENCY = _spec("dvc_weight_broadcast_latency_seconds", "histogram",
                                 "Time from the learner publishing weights to an actor loading them.",
                                 buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5))
PROCESS_RESTARTS = _spec("dvc_process_restarts_total", "counter", "Processes the coordinator restarted.",
                         ("service",))
PEERS_EXPIRED = _spec("dvc_peer_expired_total", "counter", "Peers declared dead by the heartbeat.", ("peer",))

CATALOGUE: dict[str, MetricSpec[Any]] = {
    spec.name: spec for spec in (
        ENV_STEPS, EPISODES, EPISODE_ZETA, EPISODE_SIGMA, EPISODE_KAPPA, EPISODE_XI, EPISODE_ENERGY, EPISODE_RETURN,
        TRAJECTORIES_SENT,
        TRAJECTORIES_RECEIVED, TRAJECTORIES_REJECTED, TRAJECTORIES_DROPPED, MESSAGES_REJECTED, REPLAY_STORED,
        REPLAY_OCCUPANCY, REPLAY_USES, LEARNER_UPDATES, LEARNER_TRANSITIONS, LEARNER_TRANSITIONS_RATE,
        LEARNER_LOSS, LEARNER_UPDATE_STAT, POLICY_LAG, WEIGHT_VERSION, WEIGHTS_PUBLISHED, WEIGHT_BROADCAST_LATENCY,
        PROCESS_RESTARTS, PEERS_EXPIRED,
    )
}
"""Metric name (as exposed) -> spec."""


def check_metric_name(name: str, kind: MetricKind) -> None:
    """Raises ValueError unless ``name`` follows the conventions in the module docstring."""
    if not _NAME.match(name) or "__" in name:
        raise ValueError(f"metric name {name!r} must match dvc_[a-z][a-z0-9_]* (lower snake case)")
    if kind == "counter" and (not name.endswith("_total") or name.endswith("_total_total")):
        raise ValueError(f"counter {name!r} must end in _total exactly once")
    if kind != "counter" and name.endswith("_total"):
        raise ValueError(f"{kind} {name!r} must not end in _total (reserved for counters)")
    units = _NON_BASE_UNITS.intersection(name.split("_"))
    if units:
        raise ValueError(f"metric {name!r} uses non-base unit {sorted(units)}; "
                         "use seconds, bytes, joules or a ratio")


class MetricsRegistry:
    """A service's metrics and their HTTP endpoint. Creating the same name twice returns the first."""

    def __init__(self, service: str, *, process_metrics: bool = True) -> None:
        if not _LABEL.match(service):
            raise ValueError(f"service name {service!r} must be a valid label value like 'learner'")
        self.service = service
        self.registry = CollectorRegistry(auto_describe=True)
        self._metrics: dict[str, tuple[MetricSpec[Any], Metric]] = {}
        self._server: WSGIServer | None = None
        self._thread: threading.Thread | None = None
        if process_metrics:  # process_cpu_seconds_total, process_resident_memory_bytes, ... (Linux)
            ProcessCollector(registry=self.registry)

    def counter(self, name: str, doc: str, labels: Sequence[str] = ()) -> Counter:
        return self.create(MetricSpec[Counter](name, "counter", doc, tuple(labels)))

    def gauge(self, name: str, doc: str, labels: Sequence[str] = ()) -> Gauge:
        return self.create(MetricSpec[Gauge](name, "gauge", doc, tuple(labels)))

    def histogram(self, name: str, doc: str, labels: Sequence[str] = (),
                  buckets: Sequence[float] | None = None) -> Histogram:
        bucket_bounds = tuple(buckets) if buckets is not None else None
        return self.create(MetricSpec[Histogram](name, "histogram", doc, tuple(labels), bucket_bounds))

    def create(self, spec: MetricSpec[MetricT]) -> MetricT:
        """The metric for ``spec`` (e.g. a catalogue constant), created on first use."""
        existing = self._metrics.get(spec.name)
        if existing is not None:
            if (existing[0].kind, existing[0].labels) != (spec.kind, spec.labels):
                raise ValueError(f"metric {spec.name!r} already exists as a {existing[0].kind} "
                                 f"with labels {existing[0].labels}")
            return cast(MetricT, existing[1])  # same name and kind: the metric built for this spec
        check_metric_name(spec.name, spec.kind)
        for label in spec.labels:
            if not _LABEL.match(label) or label.startswith("__"):
                raise ValueError(f"label name {label!r} of {spec.name!r} is not a valid Prometheus label")
        metric = self._build(spec)
        self._metrics[spec.name] = (spec, metric)
        return cast(MetricT, metric)  # _build makes the class spec.kind names, which MetricT is

    def _build(self, spec: MetricSpec[Any]) -> Metric:
        if spec.kind == "counter":
            # prometheus_client strips a trailing _total and adds it back on exposition: exactly once
            return Counter(spec.name, spec.doc, spec.labels, registry=self.registry)
        if spec.kind == "gauge":
            return Gauge(spec.name, spec.doc, spec.labels, registry=self.registry)
        if spec.buckets is not None:
            return Histogram(spec.name, spec.doc, spec.labels, registry=self.registry, buckets=spec.buckets)
        return Histogram(spec.name, spec.doc, spec.labels, registry=self.registry)

    def serve(self, port: int, host: str = "127.0.0.1") -> int:
        """Starts the /metrics HTTP endpoint on a daemon thread; port 0 picks one. Returns the port."""
        if self._server is not None:
            raise RuntimeError(f"{self.service} metrics are already served on port {self.port}")
        server = make_server(host, port, make_wsgi_app(self.registry), _ThreadingWSGIServer, _QuietHandler)
        thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.1},
                                  name=f"{self.service}-metrics-http", daemon=True)
        thread.start()
        self._server, self._thread = server, thread
        return int(server.server_address[1])

    @property
    def port(self) -> int | None:
        return None if self._server is None else int(self._server.server_address[1])

    def stop(self) -> None:
        """Stops the endpoint and frees its port; safe to call twice."""
        server, thread = self._server, self._thread
        self._server = self._thread = None
        if server is not None and thread is not None:
            server.shutdown()
            server.server_close()
            thread.join(timeout=5)


class _ThreadingWSGIServer(ThreadingMixIn, WSGIServer):
    daemon_threads = True  # a hung scraper must not keep the process alive


class _QuietHandler(WSGIRequestHandler):
    def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - overrides the stdlib name
        """Scrapes every few seconds would flood stderr; the process's own log is enough."""


def write_file_sd(path: str | Path, targets: Sequence[tuple[str, int, dict[str, str]]]) -> None:
    """Writes a Prometheus file_sd JSON file, atomically (Prometheus may read it at any moment).

    ``targets``: (host, port, labels) per process, e.g. ``("127.0.0.1", 9100, {"service": "learner"})``.
    """
    groups = []
    for host, port, labels in targets:
        if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
            raise ValueError(f"file_sd target {host!r} has an invalid port {port!r}")
        for key, value in labels.items():
            if not _LABEL.match(key) or key.startswith("__") or not isinstance(value, str):
                raise ValueError(f"file_sd label {key!r}={value!r} must be a valid name with a string value")
        groups.append({"targets": [f"{host}:{port}"], "labels": dict(labels)})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    temporary.write_text(json.dumps(groups, indent=2) + "\n", encoding="utf-8")
    os.replace(temporary, path)
