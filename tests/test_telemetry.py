"""Metrics (scraped over real HTTP and parsed as Prometheus text), file_sd, and log setup."""

from __future__ import annotations

import ast
import json
import logging
import os
import re
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
from prometheus_client.parser import text_string_to_metric_families

from disastervc.common.telemetry import metrics as m
from disastervc.common.telemetry.logging_setup import (
    RateLimitedLogger,
    RateLimitFilter,
    reset_logging,
    setup_logging,
)
from disastervc.common.telemetry.metrics import CATALOGUE, MetricsRegistry, check_metric_name, write_file_sd

pytestmark = pytest.mark.timeout(30)
REPO = Path(__file__).resolve().parents[1]
METRICS_SOURCE = REPO / "common" / "telemetry" / "metrics.py"
METRIC_NAME_LITERAL = re.compile(r"""["']dvc_""")
"""A string that starts with a metric name (plain, f-, r- or b-string, any quotes)."""


@pytest.fixture
def registry() -> Iterator[MetricsRegistry]:
    created = MetricsRegistry("learner")
    yield created
    created.stop()


def scrape(port: int) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    """(sample name, sorted labels) -> value, from the text a Prometheus server would read."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as response:
        assert response.status == 200
        text = response.read().decode()
    return {(sample.name, tuple(sorted(sample.labels.items()))): sample.value
            for family in text_string_to_metric_families(text) for sample in family.samples}


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


# --- metrics --------------------------------------------------------------------------------------

def test_served_metrics_scrape_with_their_names_labels_and_values(registry: MetricsRegistry) -> None:
    registry.create(m.ENV_STEPS).inc(5)
    rejected = registry.create(m.TRAJECTORIES_REJECTED)
    rejected.labels(reason="nonfinite").inc(2)
    rejected.labels(reason="shape").inc()
    registry.create(m.EPISODE_ZETA).set(0.75)
    registry.create(m.LEARNER_LOSS).labels(term="value").set(1.25)
    latency = registry.create(m.WEIGHT_BROADCAST_LATENCY)
    for seconds in (0.002, 0.003, 0.2):
        latency.observe(seconds)
    port = registry.serve(0)
    assert port > 0 and registry.port == port
    samples = scrape(port)
    assert samples[("dvc_env_steps_total", ())] == 5
    assert samples[("dvc_trajectory_batches_rejected_total", (("reason", "nonfinite"),))] == 2
    assert samples[("dvc_trajectory_batches_rejected_total", (("reason", "shape"),))] == 1
    assert samples[("dvc_episode_zeta_ratio", ())] == 0.75
    assert samples[("dvc_learner_loss", (("term", "value"),))] == 1.25
    assert samples[("dvc_weight_broadcast_latency_seconds_count", ())] == 3
    assert samples[("dvc_weight_broadcast_latency_seconds_bucket", (("le", "0.005"),))] == 2
    assert samples[("dvc_weight_broadcast_latency_seconds_sum", ())] == pytest.approx(0.205)
    assert not any(name.endswith("_total_total") for name, _ in samples)
    assert ("process_cpu_seconds_total", ()) in samples  # process metrics on the private registry


def test_the_whole_catalogue_registers_and_is_exposed(registry: MetricsRegistry) -> None:
    for spec in CATALOGUE.values():
        check_metric_name(spec.name, spec.kind)
        metric = registry.create(spec)
        child = metric.labels(*["x"] * len(spec.labels)) if spec.labels else metric
        if spec.kind == "counter":
            child.inc()
        elif spec.kind == "gauge":
            child.set(1)
        else:
            child.observe(1)
    names = {name for name, _ in scrape(registry.serve(0))}
    for spec in CATALOGUE.values():
        expected = spec.name + ("_count" if spec.kind == "histogram" else "")
        assert expected in names, expected


def project_sources() -> list[Path]:
    """Every .py file of the processes (common/ and services/) except the catalogue itself."""
    return sorted(path for folder in ("common", "services") for path in (REPO / folder).rglob("*.py")
                  if path != METRICS_SOURCE)


def test_no_metric_name_is_typed_outside_the_catalogue() -> None:
    typed = [f"{path.relative_to(REPO)}:{number}: {line.strip()}" for path in project_sources()
             for number, line in enumerate(path.read_text().splitlines(), 1) if METRIC_NAME_LITERAL.search(line)]
    assert not typed, ("metric names belong in common/telemetry/metrics.py; use catalogue.X "
                       "(metrics.create(catalogue.X), catalogue.X.name):\n" + "\n".join(typed))


def catalogue_uses(tree: ast.AST) -> tuple[set[str], set[str]]:
    """The names of the metrics module a source file uses, and those of them it creates metrics from (inside
    a ``.create(...)`` call, or the table a comprehension of ``.create(...)`` iterates)."""
    modules: set[str] = set()  # local names bound to the metrics module
    direct: dict[str, str] = {}  # local name -> the metrics module's name it was imported as
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module == "disastervc.common.telemetry":
            modules |= {alias.asname or alias.name for alias in node.names if alias.name == "metrics"}
        elif isinstance(node, ast.ImportFrom) and node.module == "disastervc.common.telemetry.metrics":
            direct |= {alias.asname or alias.name: alias.name for alias in node.names}
        elif isinstance(node, ast.Import):
            modules |= {alias.asname for alias in node.names
                        if alias.name == "disastervc.common.telemetry.metrics" and alias.asname}

    def used(root: ast.AST) -> set[str]:
        names = set()
        for node in ast.walk(root):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in modules:
                names.add(node.attr)
            elif isinstance(node, ast.Name) and node.id in direct:
                names.add(direct[node.id])
        return names

    def creates(root: ast.AST) -> bool:
        return any(isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "create"
                   for node in ast.walk(root))

    created: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "create":
            for argument in [*node.args, *node.keywords]:
                created |= used(argument)
        elif isinstance(node, (ast.ListComp, ast.SetComp, ast.GeneratorExp, ast.DictComp)):
            element = node.value if isinstance(node, ast.DictComp) else node.elt
            if creates(element):
                for generator in node.generators:
                    created |= used(generator.iter)
    return used(tree), created


def test_every_catalogue_entry_is_created_by_a_process_and_the_catalogue_lists_them_all() -> None:
    entries = {name: value for name, value in vars(m).items() if isinstance(value, m.MetricSpec)}
    assert sorted(spec.name for spec in entries.values()) == sorted(CATALOGUE)
    tables = {name: [entry for entry, spec in entries.items() if spec in value.values()]
              for name, value in vars(m).items()
              if isinstance(value, dict) and value and all(isinstance(v, m.MetricSpec) for v in value.values())}
    referenced: set[str] = set()
    created: set[str] = set()
    for path in project_sources():
        uses, creations = catalogue_uses(ast.parse(path.read_text()))
        referenced |= uses
        created |= creations

    def entries_in(names: set[str]) -> set[str]:
        return {entry for name in names for entry in ([name] if name in entries else tables.get(name, []))}

    unused = sorted(set(entries) - entries_in(referenced))
    assert not unused, f"catalogue entries nothing uses (delete them): {unused}"
    not_created = sorted(set(entries) - entries_in(created))
    assert not not_created, f"catalogue entries no process creates with metrics.create: {not_created}"


def test_two_registries_in_one_process_do_not_clash() -> None:
    actor, replay = MetricsRegistry("actor", process_metrics=False), MetricsRegistry("replay")
    try:
        actor.counter("dvc_env_steps_total", "steps").inc(3)
        replay.counter("dvc_env_steps_total", "steps").inc(7)
        actor_port, replay_port = actor.serve(0), replay.serve(0)
        assert actor_port != replay_port
        assert scrape(actor_port)[("dvc_env_steps_total", ())] == 3
        assert scrape(replay_port)[("dvc_env_steps_total", ())] == 7
        assert ("process_cpu_seconds_total", ()) not in scrape(actor_port)
    finally:
        actor.stop()
        replay.stop()


@pytest.mark.parametrize(("name", "kind", "message"), [
    ("env_steps_total", "counter", "dvc_"),
    ("dvc_env_steps", "counter", "_total"),
    ("dvc_env_steps_total_total", "counter", "exactly once"),
    ("dvc_occupancy_total", "gauge", "reserved for counters"),
    ("dvc_broadcast_latency_ms", "histogram", "non-base unit"),
    ("dvc_energy_used_kj", "gauge", "non-base unit"),
    ("dvc_Bad_Name", "gauge", "lower snake case"),
])
def test_metric_names_follow_the_conventions(registry: MetricsRegistry, name: str, kind: m.MetricKind,
                                             message: str) -> None:
    with pytest.raises(ValueError, match=message):
        registry.create(m.MetricSpec(name, kind, "doc"))


def test_factories_return_the_existing_metric_or_refuse_a_conflict(registry: MetricsRegistry) -> None:
    first = registry.counter("dvc_updates_total", "updates", labels=("learner",))
    assert registry.counter("dvc_updates_total", "updates", labels=("learner",)) is first
    with pytest.raises(ValueError, match="already exists"):
        registry.gauge("dvc_updates_total", "not a counter")
    with pytest.raises(ValueError, match="label"):
        registry.gauge("dvc_lag_seconds", "lag", labels=("bad-label",))
    histogram = registry.histogram("dvc_step_seconds", "step time", buckets=(0.1, 1.0))
    histogram.observe(0.5)
    assert registry.histogram("dvc_step_seconds", "step time") is histogram
    with pytest.raises(ValueError):
        MetricsRegistry("not a service name")


def test_stop_frees_the_endpoint(registry: MetricsRegistry) -> None:
    port = registry.serve(0)
    with pytest.raises(RuntimeError, match="already served"):
        registry.serve(0)
    registry.stop()
    registry.stop()
    assert registry.port is None
    with pytest.raises(urllib.error.URLError):
        scrape(port)
    assert registry.serve(0) > 0  # it can serve again after a stop


def test_write_file_sd(tmp_path: Path) -> None:
    path = tmp_path / "sd" / "dvc.json"
    write_file_sd(path, [("127.0.0.1", 9100, {"service": "learner"}),
                         ("127.0.0.1", 9101, {"service": "actor", "actor": "0"})])
    assert json.loads(path.read_text()) == [
        {"targets": ["127.0.0.1:9100"], "labels": {"service": "learner"}},
        {"targets": ["127.0.0.1:9101"], "labels": {"service": "actor", "actor": "0"}},
    ]
    assert os.listdir(path.parent) == ["dvc.json"]  # the temporary file was renamed into place
    with pytest.raises(ValueError, match="port"):
        write_file_sd(path, [("127.0.0.1", 0, {})])
    with pytest.raises(ValueError, match="label"):
        write_file_sd(path, [("127.0.0.1", 9100, {"__meta": "x"})])
    with pytest.raises(ValueError, match="label"):
        write_file_sd(path, [("127.0.0.1", 9100, {"actor": 0})])  # type: ignore[dict-item,unused-ignore]


# --- logging --------------------------------------------------------------------------------------

@pytest.fixture
def root_logging() -> Iterator[None]:
    root = logging.getLogger()
    level = root.level
    yield
    reset_logging()
    root.setLevel(level)


LINE = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z (?P<level>[A-Z]+) (?P<service>\w+)\[(?P<pid>\d+)\] "
                  r"(?P<logger>[\w.]+) \((?P<module>\w+):\d+\): (?P<message>.*)$")


def test_log_lines_carry_time_service_pid_and_module(tmp_path: Path, root_logging: None) -> None:
    log_file = tmp_path / "logs" / "replay.log"
    setup_logging("replay", log_file, logging.INFO)
    setup_logging("replay", log_file, "INFO")  # again: replaces its handlers, no duplicate lines
    logging.getLogger("disastervc.services.replay.service").info("stored %d sequences", 12)
    logging.getLogger("disastervc.services.replay.service").debug("below the level")
    reset_logging()
    lines = log_file.read_text().splitlines()
    assert len(lines) == 1
    match = LINE.match(lines[0])
    assert match is not None, lines[0]
    assert match["service"] == "replay" and int(match["pid"]) == os.getpid()
    assert match["logger"] == "disastervc.services.replay.service"
    assert match["module"] == "test_telemetry" and match["message"] == "stored 12 sequences"


def test_repeated_warnings_are_rate_limited_per_template(tmp_path: Path, root_logging: None) -> None:
    clock = FakeClock()
    log_file = tmp_path / "actor.log"
    root = setup_logging("actor", log_file, rate_limit_s=None)
    limit = RateLimitFilter(10.0, clock=clock)
    for handler in root.handlers:
        if getattr(handler, "_dvc_installed", False):
            handler.addFilter(limit)  # one filter on two handlers: each record is judged once
    log = logging.getLogger("disastervc.services.replay")
    for index in range(50):
        log.warning("rejected a message from %s: %s", f"actor-{index}", "nonfinite")
        log.warning("another template")
        log.info("info is never limited %d", index)
    clock.now = 10.5
    log.warning("rejected a message from %s: %s", "actor-9", "shape")
    reset_logging()
    messages = [LINE.match(line)["message"] for line in log_file.read_text().splitlines()]  # type: ignore[index]
    rejected = [text for text in messages if text.startswith("rejected")]
    assert rejected == ["rejected a message from actor-0: nonfinite",
                        "rejected a message from actor-9: shape [49 similar messages suppressed in the last 10 s]"]
    assert messages.count("another template") == 1
    assert sum(text.startswith("info is never limited") for text in messages) == 50


def test_rate_limited_logger_limits_per_key(caplog: pytest.LogCaptureFixture) -> None:
    clock = FakeClock()
    limited = RateLimitedLogger(logging.getLogger("disastervc.test.limited"), interval_s=5.0, clock=clock)
    with caplog.at_level(logging.INFO, logger="disastervc.test.limited"):
        assert limited.warning("reject:shape", "rejected %s", "one")
        assert not limited.warning("reject:shape", "rejected %s", "two")
        assert limited.warning("reject:dtype", "rejected %s", "three")
        assert not limited.warning("reject:shape", "rejected %s", "four")
        clock.now = 5.0
        assert limited.error("reject:shape", "rejected %s", "five")
        assert limited.info("other", "plain")
    assert [record.getMessage() for record in caplog.records] == [
        "rejected one", "rejected three", "rejected five [2 similar messages suppressed in the last 5 s]", "plain"]
    assert caplog.records[0].module == "test_telemetry"  # stacklevel points at the caller
    assert caplog.records[2].levelno == logging.ERROR
