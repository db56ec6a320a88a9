"""The shell every service process shares: stop on SIGTERM / SIGINT, logging, the /metrics endpoint,
and the resolved configuration from ``--config`` plus flags.

A service started by ``dvc-cluster up`` on the coordinator's host also watches its coordinator
(:func:`watch_coordinator`): PR_SET_PDEATHSIG sends it SIGTERM when the coordinator dies, and the watch
makes sure that such a stop ends the process within ``ORPHAN_EXIT_S``, even where its shutdown hangs.
"""

from __future__ import annotations

import contextlib
import errno
import faulthandler
import logging
import os
import re
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
import zmq
from prometheus_client import generate_latest

from disastervc.common.cluster.config import ClusterConfig, check_endpoint
from disastervc.common.config.loader import ConfigError, load_config_file
from disastervc.common.telemetry.logging_setup import setup_logging
from disastervc.common.telemetry.metrics import MetricsRegistry
from disastervc.common.training.config import TrainConfig
from disastervc.common.training.settings import resolve_train_config

EXIT_NO_WEIGHTS = 3
"""An actor that got no weights within ``weights_wait_s`` exits with this."""
COORDINATOR_PID_ENV = "DVC_COORDINATOR_PID"
"""Set by the coordinator on each child it starts on its own host: the pid the service is to outlive by
at most ``ORPHAN_EXIT_S`` (see :func:`watch_coordinator`)."""
ORPHAN_EXIT_S = 8.0
"""How long a service may go on once its coordinator is gone (the contract of ``dvc-cluster chaos
--kill coordinator``: no service alive 10 s after a kill -9 of it)."""
PARENT_POLL_S = 0.5


@dataclass
class ServiceSettings:
    """What a service process runs with: the run's TrainConfig and the [cluster] table."""

    train: TrainConfig
    cluster: ClusterConfig


def load_settings(config_file: Path | None, train_flags: dict[str, Any], cluster_flags: dict[str, Any],
                  algo_flags: dict[str, Any] | None = None, sim_flags: dict[str, Any] | None = None
                  ) -> ServiceSettings:
    """``--config`` then flags (None = unset; ``algo_flags`` from ``--set``, ``sim_flags`` from ``--param``)
    into validated settings. A bad [train] setting or flag is a usage error (exit status 2); a [cluster]
    one, such as missing CURVE keys, a ClickException (1)."""
    try:
        document = load_config_file(config_file) if config_file else {}
        train = resolve_train_config(config_file, train_flags, algo_flags or {}, sim_flags or {}, document)
    except (ConfigError, ValueError, TypeError) as exc:
        raise click.UsageError(str(exc)) from None
    run_dir = Path(train.run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise click.UsageError(f"--run-dir {run_dir} is a file, not a directory: give a folder path")
    for name, address in cluster_flags.items():
        if address is not None:
            try:
                check_endpoint(f"--{name}", address)
            except ValueError as exc:
                raise click.UsageError(str(exc)) from None
    try:
        cluster_values = dict(document.get("cluster", {}))
        cluster_values.update({k: v for k, v in cluster_flags.items() if v is not None})
        cluster = ClusterConfig.from_dict(cluster_values, where=f"{config_file}: [cluster]" if config_file else "flags")
    except (ConfigError, ValueError, TypeError) as exc:
        raise click.ClickException(str(exc)) from None
    return ServiceSettings(train=train, cluster=cluster)


class StopSignal:
    """Set by SIGTERM, SIGINT or SIGHUP (the terminal or SSH session went away); services poll
    ``is_set()`` in their loops and shut down cleanly. SIGHUP is left alone where it is ignored
    (``nohup``), so a run started that way outlives its terminal as asked.

    The one signal policy of every command: the first signal asks the loop to stop (a trainer then
    checkpoints, evaluates and writes its summary with ``stopped_by``), and ``announce`` is printed at
    once so the person knows what the pause is. With ``second_interrupts``, a second signal raises
    KeyboardInterrupt, cutting short what the stop is still doing (such as the final evaluation)."""

    def __init__(self, announce: str | None = None, second_interrupts: bool = False) -> None:
        self._event = threading.Event()
        self.signal_name: str | None = None
        self.announce = announce
        self.second_interrupts = second_interrupts

    def install(self) -> StopSignal:
        """The handlers; in a process started by a coordinator, also the watch of it."""
        for number in (signal.SIGTERM, signal.SIGINT):
            signal.signal(number, self._handle)
        if signal.getsignal(signal.SIGHUP) is not signal.SIG_IGN:
            signal.signal(signal.SIGHUP, self._handle)
        watch_coordinator(self)
        return self

    def _handle(self, number: int, _frame: object) -> None:
        name = signal.Signals(number).name
        if self._event.is_set() and self.second_interrupts:
            raise KeyboardInterrupt(name)
        self.signal_name = name
        self._event.set()
        if self.announce:
            with contextlib.suppress(OSError):  # fd 2: the signal may arrive while sys.stderr is mid-write
                os.write(2, f"\n{name}: {self.announce}\n".encode())

    def set(self) -> None:
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    def wait(self, seconds: float) -> bool:
        return self._event.wait(seconds)


def watch_coordinator(stop: StopSignal) -> bool:
    """In a process whose parent is the coordinator named by ``$DVC_COORDINATOR_PID``: a daemon thread
    that, once the coordinator is gone (this process was re-parented), sets ``stop`` and arms faulthandler
    to write every thread's traceback to stderr (the service's log) and exit with status 1 if the process
    still runs ``ORPHAN_EXIT_S`` later. The SIGTERM of PR_SET_PDEATHSIG asks for the same stop; this makes
    it hold when the shutdown hangs, and the traceback says where. faulthandler's timer runs outside the
    interpreter, so it fires even while the main thread is blocked in a call.

    The variable is removed from the environment, so the service's own children do not watch. False
    (nothing watched) without it, or where the parent is another process (a wrapper)."""
    value = os.environ.pop(COORDINATOR_PID_ENV, None)
    if value is None or not value.isdigit() or os.getppid() != int(value):
        return False
    coordinator = int(value)

    def watch() -> None:
        while os.getppid() == coordinator:
            time.sleep(PARENT_POLL_S)
        stop.set()
        with contextlib.suppress(OSError):
            os.write(2, f"\nthe coordinator (pid {coordinator}) is gone: stopping; a process still running "
                        f"{ORPHAN_EXIT_S:g} s from now is ended\n".encode())
        faulthandler.dump_traceback_later(ORPHAN_EXIT_S, exit=True, file=2)  # fd 2: the service's log

    threading.Thread(target=watch, name="coordinator-watch", daemon=True).start()
    return True


class DrainRequest:
    """Set by SIGUSR1, which ``dvc-cluster up`` sends the replay as the run stops, before the actors'
    SIGTERM: take in what the actors still flush and count it, instead of leaving it in the sockets. The
    coordinator starts its children with SIGUSR1 blocked (its default action ends a process), and
    ``install`` unblocks it once the handler is in place, so one sent while the replay started waits."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def install(self) -> DrainRequest:
        signal.signal(signal.SIGUSR1, lambda _number, _frame: self._event.set())
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGUSR1})
        return self

    def set(self) -> None:
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()


def start_process(service: str, log_file: Path | None, metrics_port: int | None, metrics_host: str
                  ) -> tuple[logging.Logger, MetricsRegistry]:
    """Logging to stderr (and ``log_file``), and the /metrics endpoint when a port is given."""
    setup_logging(service, log_file)
    log = logging.getLogger(f"disastervc.services.{service}")
    metrics = MetricsRegistry(service)
    if metrics_port is not None:
        try:
            port = metrics.serve(metrics_port, host=metrics_host)
        except OSError as exc:
            if exc.errno != errno.EADDRINUSE:
                raise
            raise click.ClickException(f"--metrics-port {metrics_port}: {metrics_host}:{metrics_port} is already in "
                                       f"use: pick another port (0 picks a free one) or stop the process holding "
                                       f"it") from None
        log.info("metrics on http://%s:%d/metrics", metrics_host, port)
    return log, metrics


def write_final_metrics(metrics: MetricsRegistry, path: Path | None) -> None:
    """The process's metrics as it ends, into ``path`` (``--final-metrics``): what the coordinator
    reports as the run's counters once every process has stopped, instead of a scrape taken before."""
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_bytes(generate_latest(metrics.registry))
    os.replace(temporary, path)


@contextlib.contextmanager
def binding_endpoints() -> Iterator[None]:
    """Around a service's construction: an endpoint another process already binds is a one-line
    error naming it (ZeroMQ's own is a traceback ending in "Address already in use")."""
    try:
        yield
    except zmq.ZMQError as exc:
        if exc.errno != zmq.EADDRINUSE:
            raise
        address = re.search(r"addr='([^']*)'", str(exc))
        where = address.group(1) if address else "an endpoint"
        raise click.ClickException(f"{where} is already in use (another dvc-replay or dvc-learner?): stop the "
                                   f"process holding it or give another port") from None
