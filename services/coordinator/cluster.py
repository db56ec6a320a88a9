"""One distributed run: plan the processes, launch and supervise them, show progress, stop at the
env-step budget or on a signal, evaluate the final checkpoint and write summary.json.

Without ``[[cluster.hosts]]`` every process runs on this host on fresh loopback ports. With hosts,
each runs on its host (over SSH where ``ssh_user`` is set, see :mod:`.hosts`) on ports counted from
``cluster.base_port``; the run directory is the same absolute path on every host: the learner's
checkpoints/ and tb/ are on the learner's host, the logs of remote processes come back into
RUN_DIR/logs/NAME.stdout here, and each process's settings are in RUN_DIR/process-config/NAME.json."""

from __future__ import annotations

import json
import logging
import random
import socket
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TextIO

from disastervc.common.algos.policy import ActorPolicy
from disastervc.common.cluster.config import ClusterConfig
from disastervc.common.cluster.hosts import hosts_summary
from disastervc.common.sim.scene import Scene
from disastervc.common.telemetry import metrics as catalogue
from disastervc.common.telemetry.metrics import MetricsRegistry, write_file_sd
from disastervc.common.training.checkpoint import latest_checkpoint, load_checkpoint
from disastervc.common.training.config import TrainConfig
from disastervc.common.training.learned_policies import evaluate_actor_policy
from disastervc.common.training.progress import Progress
from disastervc.common.training.run_spec import ResolvedRun
from disastervc.common.training.summary import evaluation_record
from disastervc.common.wire.security import write_signing_key
from disastervc.services.coordinator.curves import ClusterCurves, add_evaluation
from disastervc.services.coordinator.launch import (
    FINAL_METRICS_SUFFIX,
    check_remote_hosts,
    episode_log_path,
    final_metrics_from_log,
    plan_processes,
    process_spec,
)
from disastervc.services.coordinator.scrape import ClusterView, parse_samples, scrape_text, total
from disastervc.services.coordinator.supervisor import ProcessSpec, StallWatchdog, Supervisor

log = logging.getLogger(__name__)
STOP_ORDER = ("actor", "learner", "replay")
DRAIN_FIRST = ("replay",)
"""Told the run stops before the actors' SIGTERM: the replay reads what they flush and counts it as in
flight at the stop (cluster.stop_flush_s), while they make no new batch; it stops last."""
TIMELINE_FILE = "timeline.jsonl"
"""RUN_DIR file of one line per scrape (see ``ClusterRun._write_timeline``)."""


@dataclass(frozen=True)
class EarlierProgress:
    """What the earlier starts of a resumed run did: its env steps, episodes and wall time count toward
    the budget, the progress bar, the timeline and summary.json (zero for a new run)."""

    env_steps: int = 0
    episodes: int = 0
    wall_s: float = 0.0

    @classmethod
    def of(cls, run_dir: Path) -> EarlierProgress:
        """The furthest that RUN_DIR's summary.json and the last line of its timeline.jsonl record (a start
        that crashed leaves its timeline but no new summary; one that ended leaves both)."""
        records: list[dict[str, Any]] = []
        for path, read in ((run_dir / "summary.json", lambda text: [text]),
                           (run_dir / TIMELINE_FILE, lambda text: text.splitlines()[-1:])):
            try:
                lines = read(path.read_text())
                records += [json.loads(line) for line in lines if line.strip()]
            except (OSError, ValueError) as exc:  # no file, or one cut short: what the others say stands
                if path.exists():
                    log.warning("resume: %s unreadable (%s): the run's earlier progress is counted without it",
                                path, exc)
        records = [r for r in records if isinstance(r, dict)]

        def furthest(key: str) -> float:
            values = [r[key] for r in records if isinstance(r.get(key), (int, float))]
            return max(values, default=0)

        return cls(int(furthest("env_steps")), int(furthest("episodes")), float(furthest("wall_s")))


_HANDED_OUT: set[int] = set()


def ephemeral_port_floor() -> int:
    """The lowest port the kernel draws as a local port for outgoing connections."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768  # Linux's default


def free_port(host: str = "127.0.0.1") -> int:
    """A port nothing listens on, below the kernel's ephemeral range where it can: a ZeroMQ socket that
    connects before its peer binds retries from ephemeral local ports, and TCP on loopback connects to
    itself when the local port it draws is the one it dials (the port is then held, and the peer's bind
    fails with "Address already in use"). Ports outside the range are never drawn as local ports."""
    low = ephemeral_port_floor()
    candidates = random.sample(range(max(1024, low - 12_000), low), 64) if low > 2048 else []
    for port in candidates:
        if port in _HANDED_OUT:  # not yet bound by whoever got it: do not give it twice
            continue
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
            try:
                probe.bind((host, port))
            except OSError:
                continue
        _HANDED_OUT.add(port)
        return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))
        return int(probe.getsockname()[1])


def loopback_endpoints(cluster: ClusterConfig) -> ClusterConfig:
    """The cluster config with fresh free loopback ports for the three endpoints (a multi-host config
    is returned as it is: its ports come from ``base_port``)."""
    if cluster.hosts:
        return cluster
    return replace(cluster, trajectories=f"tcp://127.0.0.1:{free_port()}",
                   batches=f"tcp://127.0.0.1:{free_port()}", weights=f"tcp://127.0.0.1:{free_port()}")


def loadable_config(run: ResolvedRun, cluster: ClusterConfig) -> dict[str, Any]:
    """The resolved settings in the config-file layout every service's --config reads."""
    train = run.train
    values = train.to_dict()
    # the serviced-set radius in force is written as a number (a run's settings show it resolved)
    radius_m = run.params.resolved_service_radius_m
    return {"train": {k: v for k, v in values.items() if k not in ("algo_overrides", "sim_params")},
            "algo": train.algo_overrides, "sim": {**train.sim_params, "service_radius_m": radius_m},
            "cluster": cluster.to_dict()}


def with_weights_key(cluster: ClusterConfig, run_dir: Path) -> ClusterConfig:
    """``cluster`` signing its weights: with the configured key, or on one host with RUN_DIR/weights.key
    (made 0600 if missing), so no process that cannot read the run's files has its weights loaded. Hosts
    reached over SSH sign only with a configured key (the file must be at its path on every host)."""
    if cluster.weights_key_file is not None or cluster.hosts:
        return cluster
    return replace(cluster, weights_key_file=str(write_signing_key(run_dir / "weights.key")))


STALLED = "stalled"
"""What a run lists as failed when its env steps stopped moving (see ClusterConfig.stall_timeout_s)."""


@dataclass
class RunResult:
    summary: dict[str, Any]
    run_dir: Path
    interrupted: bool


class ClusterRun:
    """Coordinator of replay + learner + N actors (or, for ca2c, a synchronous learner alone)."""

    def __init__(self, train: TrainConfig, cluster: ClusterConfig, metrics_port: int | None = None,
                 show_progress: bool = True, scene: Scene | None = None) -> None:
        """``scene``: ``train.scene`` if the caller already loaded it (it is loaded once per process)."""
        self.train = train
        self.cluster = cluster
        self.run_dir = Path(train.run_dir).resolve()
        self.train = replace(train, run_dir=str(self.run_dir))
        self.synchronous = train.algo == "ca2c"
        self.show_progress = show_progress
        self.metrics = MetricsRegistry("coordinator")
        self.metrics_port = metrics_port
        self.m_restarts = self.metrics.create(catalogue.PROCESS_RESTARTS)
        self.m_env_steps = self.metrics.create(catalogue.CLUSTER_ENV_STEPS)
        self.m_running = self.metrics.create(catalogue.CLUSTER_PROCESSES_RUNNING)
        self.view = ClusterView()
        self.last_metrics_text: dict[str, str] = {}
        self.training_episodes: dict[str, float] = {}
        """Means of the latest finished episodes (the last ``episode/...`` point), as dvc-train reports them."""
        self.final_counters: set[str] = set()
        """Processes whose counters in summary.json are those they ended with (the others': a last scrape)."""
        self.process_configs: dict[Path, str] = {}
        if cluster.hosts:
            actors = 0 if self.synchronous else sum(host.actors for host in cluster.hosts)
            if actors != train.actors:
                log.info("the hosts run %d actors (train.actors = %d is not used)", actors, train.actors)
            self.train = replace(self.train, actors=max(actors, 1))
        self.run_spec = ResolvedRun.resolve(self.train, scene)
        self.earlier = EarlierProgress.of(self.run_dir) if train.resume else EarlierProgress()

    def plan(self) -> list[ProcessSpec]:
        if self.cluster.hosts:
            return self._plan_hosts()
        config_path = self.run_dir / "config.json"
        base = (sys.executable, "-m")
        common = ("--config", str(config_path))
        logs = self.run_dir / "logs"
        host = self.cluster.metrics_host
        specs: list[ProcessSpec] = []

        def port() -> int:
            return free_port(host) if self.cluster.base_metrics_port == 0 else \
                self.cluster.base_metrics_port + len(specs)

        def final(name: str) -> tuple[str, str]:
            return ("--final-metrics", str(self.run_dir / "metrics" / f"{name}{FINAL_METRICS_SUFFIX}"))

        if not self.synchronous:
            p = port()
            specs.append(ProcessSpec("replay", "replay", (*base, "disastervc.services.replay", *common,
                                     "--metrics-port", str(p), "--log-file", str(logs / "replay.log"),
                                     *final("replay")), logs / "replay.stdout", p, host))
        p = port()
        learner_extra = ("--synchronous",) if self.synchronous else ()
        specs.append(ProcessSpec("learner", "learner", (*base, "disastervc.services.learner", *common,
                                 *learner_extra, "--metrics-port", str(p), "--log-file", str(logs / "learner.log"),
                                 *final("learner")), logs / "learner.stdout", p, host, restart_extra=("--resume",)))
        for index in range(0 if self.synchronous else self.train.actors):
            p = port()
            specs.append(ProcessSpec(f"actor{index}", "actor", (*base, "disastervc.services.actor", *common,
                                     "--actor-id", str(index), "--metrics-port", str(p),
                                     "--log-file", str(logs / f"actor{index}.log"), *final(f"actor{index}"),
                                     "--episode-log", str(episode_log_path(self.run_dir, f"actor{index}"))),
                                     logs / f"actor{index}.stdout", p, host))
        return specs

    def _plan_hosts(self) -> list[ProcessSpec]:
        """Every process on its host; each gets its own config file (its endpoints, its /metrics
        interface), which a remote process's ssh command writes on its host."""
        specs: list[ProcessSpec] = []
        for planned in plan_processes(self.cluster, self.run_dir, self.synchronous):
            text = json.dumps(loadable_config(self.run_spec, planned.cluster), indent=1)
            self.process_configs[planned.config_path] = text
            specs.append(process_spec(planned, text, self.run_dir, grace_s=self.cluster.stop_timeout_s))
        return specs

    def write_run_files(self, specs: list[ProcessSpec], coordinator_port: int) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "config.json").write_text(json.dumps(loadable_config(self.run_spec, self.cluster), indent=1))
        for path, text in self.process_configs.items():
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text + "\n")
        targets = [(s.host, s.metrics_port, {"service": s.service, "process": s.name}) for s in specs]
        targets.append((self.cluster.metrics_host, coordinator_port, {"service": "coordinator",
                                                                      "process": "coordinator"}))
        write_file_sd(self.run_dir / "prometheus_targets.json", targets)

    def run(self, stop) -> RunResult:  # noqa: ANN001 - StopSignal
        if self.cluster.hosts:
            check_remote_hosts(self.cluster)  # fail before anything starts, naming the host
            for entry in hosts_summary(self.cluster.hosts):
                log.info("host %s (%s): services %s, %d actors", entry["address"], entry["ssh"] or "this host",
                         entry["services"], entry["actors"])
        self.cluster = with_weights_key(self.cluster, self.run_dir)
        specs = self.plan()
        coordinator_port = self.metrics.serve(self.metrics_port or 0, host=self.cluster.metrics_host)
        self.write_run_files(specs, coordinator_port)
        supervisor = Supervisor(specs, self.cluster.restart_budget, self.cluster.restart_backoff_s,
                                on_restart=lambda service: self.m_restarts.labels(service=service).inc(),
                                pid_file=self.run_dir / "processes.json")
        started = time.perf_counter()
        failed: list[str] = []
        supervisor.start_all()
        with ClusterCurves(self.run_dir / "tb") as curves:
            try:
                failed = self._watch(supervisor, specs, stop, curves)
            finally:
                supervisor.stop(STOP_ORDER, self.cluster.stop_timeout_s, drain_first=DRAIN_FIRST)
                self.metrics.stop()
            summary = self._summary(supervisor, time.perf_counter() - started, failed)
            # the learner's statistics as it ended, where no scrape caught its last update (a short run)
            curves.add(summary["env_steps"], {}, self.last_metrics_text.get("learner"))
        # the same field as dvc-train's summary: "budget", the signal's name, or "failed"
        summary["stopped_by"] = (stop.signal_name or "signal") if stop.is_set() else "failed" if failed else "budget"
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
        add_evaluation(self.run_dir / "tb", summary)
        return RunResult(summary=summary, run_dir=self.run_dir, interrupted=stop.is_set())

    def _watch(self, supervisor: Supervisor, specs: list[ProcessSpec], stop,  # noqa: ANN001
               curves: ClusterCurves) -> list[str]:
        """Supervise until the env-step budget, a stop signal, a process out of restarts (its name is
        returned) or env steps that stopped moving (``STALLED`` is returned)."""
        started = time.perf_counter()
        watchdog = StallWatchdog(self.cluster.stall_timeout_s)
        earlier = self.earlier
        if earlier.env_steps:
            log.info("resumed run: %d env steps, %d episodes and %.0f s of earlier starts count toward the budget "
                     "of %d", earlier.env_steps, earlier.episodes, earlier.wall_s, self.train.total_env_steps)
        # timeline.jsonl: the whole run's, as summary.json (a resumed run appends to it)
        with Progress(self.train.total_env_steps, initial=earlier.env_steps, enabled=self.show_progress) as progress, \
                (self.run_dir / TIMELINE_FILE).open("a" if self.train.resume else "w") as timeline:
            while not stop.wait(self.cluster.scrape_interval_s):
                failed = supervisor.poll()
                if failed:
                    log.error("%s crashed more than %d times: stopping the run", ", ".join(failed),
                              self.cluster.restart_budget)
                    return failed
                reports = {}
                for spec in specs:
                    text = scrape_text(spec.host, spec.metrics_port)
                    if text is not None:
                        self.last_metrics_text[spec.name] = text
                        report = self.view.update(spec.name, parse_samples(text))
                        if report is not None:
                            reports[spec.name] = report
                self._write_timeline(timeline, time.perf_counter() - started, reports)
                env_steps = self._env_steps()
                curves.add(env_steps, reports, self.last_metrics_text.get("learner"))
                self.training_episodes = curves.recent_means()
                self.m_env_steps.set(env_steps)
                self.m_running.set(supervisor.running())
                progress.update(env_steps, self.view.count(catalogue.LEARNER_UPDATES.name),
                                self._episodes(), self.view.latest_episode)
                if env_steps >= self.train.total_env_steps:
                    log.info("env-step budget reached (%d)", env_steps)
                    return []
                if watchdog.stalled(env_steps):
                    log.error("env steps have stayed at %d for %g s (cluster.stall_timeout_s): stopping the run",
                              env_steps, watchdog.timeout_s)
                    return [STALLED]
        return []

    def _env_steps(self) -> int:
        """The whole run's env steps: the earlier starts' and this start's actors'."""
        return self.earlier.env_steps + self.view.count(catalogue.ENV_STEPS.name)

    def _episodes(self) -> int:
        return self.earlier.episodes + self.view.count(catalogue.EPISODES.name)

    def _write_timeline(self, timeline: TextIO, wall_s: float, reports: dict[str, dict[str, float]]) -> None:
        """One JSON line per scrape: the run's counters and the episodes finished since the last one
        (each process's newest; the curves of ``timeline.jsonl`` that a cluster run is read by). Wall time, env
        steps and episodes are the whole run's: a resumed run's go on from its earlier starts'."""
        view = self.view
        line = {"wall_s": round(self.earlier.wall_s + wall_s, 2), "env_steps": self._env_steps(),
                "updates": view.count(catalogue.LEARNER_UPDATES.name),
                "transitions": view.count(catalogue.LEARNER_TRANSITIONS.name),
                "episodes": self._episodes(), "episode_reports": reports}
        timeline.write(json.dumps(line) + "\n")
        timeline.flush()

    def _fold_final_metrics(self, supervisor: Supervisor) -> None:
        """Each process's metrics as it ended (its --final-metrics file, or for a remote one the copy its
        wrapper printed into its log) replace its last scrape, so summary.json counts what the processes
        did until they stopped, not until a scrape before."""
        for name, managed in supervisor.processes.items():
            path = self.run_dir / "metrics" / f"{name}{FINAL_METRICS_SUFFIX}"
            text: str | None = None
            if path.is_file():
                text = path.read_text()
                path.unlink()
            elif managed.spec.remote and managed.spec.log_path.is_file():  # printed back by its wrapper
                with managed.spec.log_path.open("rb") as log_file:
                    log_file.seek(managed.log_offset)  # the latest start's output: never an earlier one's
                    text = final_metrics_from_log(log_file.read().decode(errors="replace"))
            if text is not None:
                self.last_metrics_text[name] = text
                self.view.update(name, parse_samples(text))
                self.final_counters.add(name)

    def _summary(self, supervisor: Supervisor, wall_s: float, failed: list[str]) -> dict[str, Any]:
        self._fold_final_metrics(supervisor)
        view = self.view
        earlier = self.earlier
        summary: dict[str, Any] = {
            "algo": self.train.algo, "scene": self.train.scene, "run_dir": str(self.run_dir),
            "env_steps": self._env_steps(), "episodes": self._episodes(),
            "updates": 0, "weight_version": view.weight_version, "wall_s": round(earlier.wall_s + wall_s, 1),
            **view.transport(), "messages_rejected": view.count(catalogue.MESSAGES_REJECTED.name),
            "replay_batches_dropped": view.count(catalogue.REPLAY_BATCHES_DROPPED.name),
            "replay_batches_served": view.count(catalogue.REPLAY_BATCHES_SERVED.name),
            "restarts": {m.spec.name: m.restarts for m in supervisor.processes.values()},
            "failed": failed, "training_episodes": self.training_episodes,
            "last_training_episode": view.latest_episode, "checkpoint": None, "evaluation": {},
            "evaluation_greedy": {},
        }
        if self.train.resume:  # what the earlier starts did (counted in env_steps, episodes and wall_s)
            summary["earlier_starts"] = {"env_steps": earlier.env_steps, "episodes": earlier.episodes,
                                         "wall_s": round(earlier.wall_s, 1)}
        summary["processes"] = self._process_report(supervisor)
        if self.cluster.hosts:
            # the learner's checkpoints are on its host: without a shared run directory the final
            # evaluation below finds none, and the update count comes from its last scrape
            summary["updates"] = view.count(catalogue.LEARNER_UPDATES.name)
            summary["hosts"] = hosts_summary(self.cluster.hosts)
            for name, managed in supervisor.processes.items():
                summary["processes"][name]["host"] = managed.spec.remote or managed.spec.host
        summary.update(self._final_evaluation())
        return summary

    def _process_report(self, supervisor: Supervisor) -> dict[str, Any]:
        """Per process: pids it ran as, exit codes, restarts, and key values of the metrics it ended with
        (``counters``: "final"; "last_scrape" where none came back, e.g. a remote process that was killed),
        whose full text is kept in RUN_DIR/metrics/NAME.prom."""
        folder = self.run_dir / "metrics"
        folder.mkdir(exist_ok=True)
        report: dict[str, Any] = {}
        for name, managed in supervisor.processes.items():
            text = self.last_metrics_text.get(name, "")
            (folder / f"{name}.prom").write_text(text)
            samples = parse_samples(text) if text else {}
            entry: dict[str, Any] = {"pids": managed.pids, "exit_codes": managed.exit_codes,
                                     "restarts": managed.restarts,
                                     "counters": "final" if name in self.final_counters else "last_scrape"}
            for key, spec in (("env_steps", catalogue.ENV_STEPS), ("updates", catalogue.LEARNER_UPDATES),
                              ("weight_version", catalogue.WEIGHT_VERSION),
                              ("batches_sent", catalogue.TRAJECTORIES_SENT),
                              ("batches_received", catalogue.TRAJECTORIES_RECEIVED),
                              ("batches_in_flight_at_stop", catalogue.TRAJECTORIES_IN_FLIGHT_AT_STOP),
                              ("batches_served", catalogue.REPLAY_BATCHES_SERVED)):
                if spec.name in samples:
                    entry[key] = total(samples, spec.name)
            if catalogue.TRAJECTORIES_DROPPED.name in samples:
                entry["batches_unsent_at_stop"] = total(samples, catalogue.TRAJECTORIES_DROPPED.name,
                                                        reason="stopped")
            if catalogue.LEARNER_BATCHES_RECEIVED.name in samples:
                entry["batches_by_actor"] = {labels.get("actor", "?"): value for labels, value
                                             in samples[catalogue.LEARNER_BATCHES_RECEIVED.name]}
            report[name] = entry
        return report

    def _final_evaluation(self) -> dict[str, Any]:
        path = latest_checkpoint(self.run_dir / "checkpoints")
        if path is None:
            log.warning("no checkpoint in %s: nothing to evaluate", self.run_dir / "checkpoints")
            return {}
        document = load_checkpoint(path)
        counters = document["learner"]["counters"]
        result: dict[str, Any] = {"updates": int(counters["updates"]),
                                  "weight_version": int(counters["weight_version"]), "checkpoint": str(path)}
        if self.train.eval_episodes > 0:
            policy = ActorPolicy.from_learner_state(document["learner"])
            sampled, greedy = (evaluate_actor_policy(policy, self.run_spec.scene, self.train.eval_episodes,
                                                     self.train.sim_params, seed=self.train.seed, greedy=mode,
                                                     algo=self.train.algo).means()
                               for mode in (False, True))
            result.update(sampled)
            result["evaluation"] = evaluation_record(sampled, self.train.eval_episodes)
            result["evaluation_greedy"] = evaluation_record(greedy, self.train.eval_episodes, greedy=True)
        return result
