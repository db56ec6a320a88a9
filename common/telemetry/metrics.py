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
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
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

    def with_buckets(self, buckets: Iterable[float]) -> MetricSpec[MetricT]:
        """This entry with bucket bounds known only at run time (a histogram's, e.g. up to the replay's b_K)."""
        return replace(self, buckets=tuple(buckets))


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
# The only place a dvc_ name is written: services create their metrics with ``metrics.create(catalogue.X)``
# and the coordinator reads scraped samples by ``catalogue.X.name`` (tests/test_telemetry.py checks both).

# actors (and the learner in synchronous mode)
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
TRAJECTORIES_DROPPED = _spec("dvc_trajectory_batches_dropped_total", "counter",
                             "Trajectory batches dropped (reason: hwm at the actor, evicted at the replay).",
                             ("reason",))
WEIGHT_VERSION = _spec("dvc_actor_weight_version", "gauge", "Weight version an actor acts with.", ("actor",))
ACTOR_POLICY_LAG = _spec("dvc_actor_policy_lag_versions", "gauge",
                         "Newest weight version seen minus the version acting.", ("actor",))
WEIGHT_BROADCAST_LATENCY = _spec("dvc_weight_broadcast_latency_seconds", "histogram",
                                 "Time from the learner publishing weights to an actor loading them.",
                                 buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5))
ACTOR_SEND_BLOCKED = _spec("dvc_actor_send_blocked_total", "counter",
                           "Send attempts that timed out because the replay pushed back.")
ACTOR_SECONDS = _spec("dvc_actor_seconds_total", "counter", "Where the actor's time goes: env, policy, "
                      "encode, waiting (for the replay to take a batch), other.", ("part",))

# every service
MESSAGES_REJECTED = _spec("dvc_messages_rejected_total", "counter",
                          "Messages of any kind refused (reason = ProtocolError.reason or 'invalid').", ("reason",))

# replay
TRAJECTORIES_RECEIVED = _spec("dvc_trajectory_batches_received_total", "counter",
                              "Trajectory batches the replay accepted.")
TRAJECTORIES_REJECTED = _spec("dvc_trajectory_batches_rejected_total", "counter",
                              "Trajectory batches refused by decode (reason: ProtocolError.reason).",
                              ("reason",))
TRAJECTORIES_IN_FLIGHT_AT_STOP = _spec(
    "dvc_trajectory_batches_in_flight_at_stop_total", "counter",
    "Trajectory batches that reached the replay after its stop began: checked and counted, not stored "
    "(in flight at the stop, not lost).")
REPLAY_INTAKE = _spec("dvc_replay_intake_batches_total", "counter",
                      "Valid trajectory batches by actor and outcome: accepted into the RER, set_aside (the actor "
                      "was over its share), refused (over its share with one set aside).", ("actor", "outcome"))
REPLAY_BATCHES_SERVED = _spec("dvc_replay_batches_served_total", "counter", "Batches sent to the learner.")
REPLAY_BATCHES_REPEATED = _spec("dvc_replay_batches_repeated_total", "counter",
                                "Uses sent as a batch_repeat: the id only, the learner held the batch.")
REPLAY_BATCHES_DROPPED = _spec("dvc_replay_batches_dropped_total", "counter",
                               "Batches evicted before their b_K uses (learner too slow).")
REPLAY_TRANSITIONS_DROPPED = _spec("dvc_replay_transitions_dropped_total", "counter",
                                   "Transitions evicted before their b_K uses.")
REPLAY_OCCUPANCY = _spec("dvc_replay_occupancy_batches", "gauge", "Batches the RER holds now.")
REPLAY_CAPACITY = _spec("dvc_replay_capacity_batches", "gauge", "RER capacity b_M.")
REPLAY_USES = _spec("dvc_replay_uses_per_batch", "histogram", "Uses a batch had when it was served.")
"""Its buckets are 1..b_K, known when the replay starts: created with :meth:`MetricSpec.with_buckets`."""
REPLAY_STALE_REQUESTS = _spec("dvc_replay_stale_requests_total", "counter",
                              "Requests dropped because their learner connection was gone.")
REPLAY_REQUESTS_WAITING = _spec("dvc_replay_learner_requests_waiting", "gauge", "Learner requests not yet answered.")
REPLAY_REQUESTS_DROPPED = _spec("dvc_replay_requests_dropped_total", "counter",
                                "Waiting requests dropped with their connection (full_pipe: it asks and does not "
                                "read; gone: it disconnected).", ("reason",))

# learner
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
WEIGHTS_PUBLISHED = _spec("dvc_weights_published_total", "counter", "Weight messages the learner published.")
LEARNER_WEIGHT_VERSION = _spec("dvc_learner_weight_version", "gauge", "Newest weight version published.")
LEARNER_BATCHES_RECEIVED = _spec("dvc_learner_batches_received_total", "counter",
                                 "Batches received from the replay, by the actor that made them.", ("actor",))
LEARNER_WAIT_SECONDS = _spec("dvc_learner_wait_seconds_total", "counter", "Time spent waiting for batches.")
LEARNER_UPDATE_SECONDS = _spec("dvc_learner_update_seconds_total", "counter", "Time spent in updates.")
LEARNER_CHECKPOINTS = _spec("dvc_learner_checkpoints_total", "counter", "Checkpoints written.")
LEARNER_UPDATES_SKIPPED = _spec("dvc_learner_updates_skipped_total", "counter",
                                "Updates not made: the loss or gradient norm was not finite.")

# coordinator
PROCESS_RESTARTS = _spec("dvc_process_restarts_total", "counter", "Processes the coordinator restarted.",
                         ("service",))
CLUSTER_ENV_STEPS = _spec("dvc_cluster_env_steps", "gauge", "Env steps taken by all actors so far.")
CLUSTER_PROCESSES_RUNNING = _spec("dvc_cluster_processes_running", "gauge", "Child processes alive.")


def _catalogue(entries: Sequence[object]) -> dict[str, MetricSpec[Any]]:
    specs = [entry for entry in entries if isinstance(entry, MetricSpec)]
    by_name = {spec.name: spec for spec in specs}
    if len(by_name) != len(specs):
        raise ValueError("two catalogue entries have the same metric name")
    return by_name


CATALOGUE: dict[str, MetricSpec[Any]] = _catalogue(list(globals().values()))
"""Metric name (as exposed) -> spec: every entry above."""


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
