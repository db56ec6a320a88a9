"""Child processes of a run: start, watch, restart with backoff within a budget, stop in order.

Children run in their own sessions, so a Ctrl-C in the terminal reaches only the coordinator, which
then stops them in a chosen order (actors, learner, replay): SIGTERM, then SIGKILL after a timeout. The
replay is told first (SIGUSR1) that the run is stopping, so it takes in what the actors still flush.

A process on another host is its local ``ssh`` child (``ProcessSpec.remote``): it is signalled
through the SSH session, by the lines ``TERM`` / ``KILL`` on its stdin that the remote wrapper
(:data:`disastervc.services.coordinator.launch.REMOTE_WRAPPER`) turns into signals; killing the
local ssh closes that stdin, and the wrapper then stops the remote process too.

Children die with the coordinator: each asks the kernel (Linux ``PR_SET_PDEATHSIG``) for a SIGTERM
when the coordinator goes, however it goes (kill -9 included), so no service is left running under
PID 1; a local service also watches the coordinator's pid (``$DVC_COORDINATOR_PID``), which ends it
within ``ORPHAN_EXIT_S`` of the coordinator's death should its shutdown hang. A replay or learner
that exits while the run goes on, even with status 0 (a SIGTERM from someone else), is restarted like a
crashed one; only an actor may finish on its own.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from disastervc.services.runtime import COORDINATOR_PID_ENV

log = logging.getLogger(__name__)
REMOTE_KILL_WAIT_S = 2.0
"""After asking a remote process to SIGKILL, how long its ssh gets to report the exit."""
PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
DRAIN_SIGNAL = signal.SIGUSR1
"""Sent to the replay as the run stops, before the actors' SIGTERM: an orderly stop, not a fault, so it
reads on what the actors flush (a replay that gets SIGTERM alone exits at once, as before a restart)."""
REMOTE_SIGNAL_LINES: dict[int, bytes] = {signal.SIGKILL: b"KILL\n", DRAIN_SIGNAL: b"USR1\n"}
"""What the remote wrapper reads as each signal (any other: TERM)."""
FINISHING_SERVICES = frozenset({"actor"})
"""Services that may exit 0 on their own (an actor that reached --max-env-steps); any other exit of a
replay or learner while the run goes on is restarted."""


def parent_death_signal() -> Callable[[], None] | None:
    """A ``preexec_fn`` that has the kernel SIGTERM the child when this process (strictly: the thread
    that starts it) dies; None off Linux. libc is resolved here, before any fork: dlopen in a child
    forked from a threaded parent can deadlock."""
    if not sys.platform.startswith("linux"):
        return None
    prctl = ctypes.CDLL(None, use_errno=True).prctl
    parent = os.getpid()

    def arm() -> None:
        # held until the replay has its handler (it unblocks it then): a SIGUSR1 that came while the
        # child was starting would end it, as the default action of SIGUSR1 does
        signal.pthread_sigmask(signal.SIG_BLOCK, {DRAIN_SIGNAL})
        if prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) != 0:
            os._exit(126)
        if os.getppid() != parent:  # the coordinator died before the call: no signal will come
            os._exit(125)
    return arm


@dataclass(frozen=True)
class ProcessSpec:
    """One service process: its name (``actor0``, ``learner``, ``replay``), kind and command line."""

    name: str
    service: str
    argv: tuple[str, ...]
    log_path: Path
    metrics_port: int
    host: str = "127.0.0.1"
    restart_extra: tuple[str, ...] = ()
    """Flags added when the process is restarted (the learner resumes from its checkpoint)."""
    remote: str | None = None
    """``user@address`` when ``argv`` is the ssh command running the process on another host."""
    cwd: str | None = None
    """Working directory of a local process (None: the coordinator's)."""


@dataclass
class ManagedProcess:
    spec: ProcessSpec
    popen: subprocess.Popen | None = None
    restarts: int = 0
    restart_at: float | None = None
    exit_codes: list[int] = field(default_factory=list)
    pids: list[int] = field(default_factory=list)
    finished: bool = False
    """Exited 0 on its own (e.g. an actor that reached --max-env-steps): not restarted."""
    log_offset: int = 0
    """Where the latest start's output begins in ``spec.log_path`` (every start appends to it)."""


class StallWatchdog:
    """Says when a count (the run's env steps) has not moved for ``timeout_s``: a run whose actors are
    all blocked (a replay gone for good, a learner that takes nothing) fails instead of waiting forever."""

    def __init__(self, timeout_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        self.timeout_s = timeout_s
        self._clock = clock
        self._count = 0.0  # env steps start at 0: a run that never steps stalls from its start
        self._moved_at = clock()

    def stalled(self, count: float) -> bool:
        """Record the count now; whether it has stayed the same for ``timeout_s``."""
        now = self._clock()
        if count != self._count:
            self._count, self._moved_at = count, now
            return False
        return now - self._moved_at >= self.timeout_s


class Supervisor:
    """Starts the processes of ``specs``; ``poll()`` restarts crashed ones; ``stop()`` ends them all."""

    def __init__(self, specs: list[ProcessSpec], restart_budget: int, restart_backoff_s: float,
                 on_restart=None, pid_file: Path | None = None) -> None:  # noqa: ANN001 - callable(service)
        self.processes = {spec.name: ManagedProcess(spec) for spec in specs}
        self.pid_file = pid_file
        self.restart_budget = restart_budget
        self.restart_backoff_s = restart_backoff_s
        self.on_restart = on_restart
        self._arm_child = parent_death_signal()

    def start_all(self) -> None:
        for managed in self.processes.values():
            self._start(managed)

    def _start(self, managed: ManagedProcess) -> None:
        spec = managed.spec
        spec.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(spec.log_path, "ab") as log_file:
            managed.log_offset = log_file.tell()
            argv = list(spec.argv) + (list(spec.restart_extra) if managed.restarts else [])
            # a remote process's stdin is the control channel of its wrapper (TERM / KILL, EOF)
            managed.popen = subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT,
                                             stdin=subprocess.PIPE if spec.remote else subprocess.DEVNULL,
                                             start_new_session=True, cwd=spec.cwd, preexec_fn=self._arm_child,
                                             env=self._environment(spec))
        managed.restart_at = None
        managed.pids.append(managed.popen.pid)
        where = f" on {spec.remote} via ssh" if spec.remote else ""
        log.info("started %s%s (pid %d): log %s", spec.name, where, managed.popen.pid, spec.log_path)
        self._write_pids()

    @staticmethod
    def _environment(spec: ProcessSpec) -> dict[str, str]:
        """The child's environment: unbuffered output, and for a local process this coordinator's pid,
        which the service watches (:func:`~disastervc.services.runtime.watch_coordinator`)."""
        environment = {**os.environ, "PYTHONUNBUFFERED": "1"}
        environment.pop(COORDINATOR_PID_ENV, None)
        if spec.remote is None:
            environment[COORDINATOR_PID_ENV] = str(os.getpid())
        return environment

    def _write_pids(self) -> None:
        """RUN_DIR/processes.json: the live pid of every process (for operators and fault injection)."""
        if self.pid_file is None:
            return
        live = {name: {"pid": m.popen.pid if m.popen else None, "service": m.spec.service,
                       "restarts": m.restarts, "metrics_port": m.spec.metrics_port,
                       "metrics_host": m.spec.host, "remote": m.spec.remote}
                for name, m in self.processes.items()}
        temporary = self.pid_file.with_suffix(".tmp")
        temporary.write_text(json.dumps(live, indent=1))
        os.replace(temporary, self.pid_file)

    def poll(self) -> list[str]:
        """Restart crashed processes whose backoff has passed; returns names that failed for good."""
        now = time.monotonic()
        failed = []
        for managed in self.processes.values():
            if managed.finished:
                continue
            code = managed.popen.poll() if managed.popen is not None else None
            if code is not None and managed.restart_at is None:
                managed.exit_codes.append(code)
                self._close_control(managed)
                if code == 0 and managed.spec.service in FINISHING_SERVICES:
                    managed.finished = True
                    continue
                if managed.restarts >= self.restart_budget:
                    failed.append(managed.spec.name)
                    continue
                delay = self.restart_backoff_s * 2 ** managed.restarts
                managed.restart_at = now + delay
                why = " while the run goes on" if code == 0 else ""
                log.warning("%s exited with %d%s; restart %d/%d in %.1f s", managed.spec.name, code, why,
                            managed.restarts + 1, self.restart_budget, delay)
            if managed.restart_at is not None and now >= managed.restart_at:
                managed.restarts += 1
                self._start(managed)
                if self.on_restart is not None:
                    self.on_restart(managed.spec.service)
        return failed

    def running(self) -> int:
        return sum(m.popen is not None and m.popen.poll() is None for m in self.processes.values())

    def stop(self, order: tuple[str, ...], timeout_s: float, drain_first: tuple[str, ...] = ()) -> None:
        """SIGTERM the services of each kind in ``order`` (waiting for each kind), SIGKILL stragglers;
        every child is gone when this returns. The services of ``drain_first`` get SIGUSR1 before anything
        else: the run is stopping (the replay then takes in what the actors still send, see
        :data:`DRAIN_SIGNAL`)."""
        deadline = time.monotonic() + timeout_s
        for managed in self.processes.values():
            if managed.spec.service in drain_first:
                self._signal(managed, DRAIN_SIGNAL)
        for service in order:
            group = [m for m in self.processes.values() if m.spec.service == service]
            for managed in group:
                self._signal(managed, signal.SIGTERM)
            per_kind = max(0.5, (deadline - time.monotonic()) / max(1, len(order)))
            self._wait(group, time.monotonic() + per_kind)
        leftover = list(self.processes.values())
        self._wait(leftover, deadline)
        stragglers = [m for m in leftover if m.popen is not None and m.popen.poll() is None]
        for managed in stragglers:
            log.warning("%s did not stop in time: SIGKILL", managed.spec.name)
            self._signal(managed, signal.SIGKILL)
        # a remote SIGKILL travels through the session; then the local ssh goes too, which the
        # remote wrapper also answers with SIGKILL once its grace runs out
        self._wait([m for m in stragglers if m.spec.remote], time.monotonic() + REMOTE_KILL_WAIT_S)
        for managed in stragglers:
            assert managed.popen is not None
            if managed.popen.poll() is None:
                self._kill_local(managed)
            managed.popen.wait(timeout=5)
        for managed in leftover:
            if managed.popen is not None and managed.restart_at is None and not managed.finished:
                managed.exit_codes.append(managed.popen.returncode)
            self._close_control(managed)

    @staticmethod
    def _signal(managed: ManagedProcess, number: int) -> None:
        if managed.popen is None or managed.popen.poll() is not None:
            return
        if managed.spec.remote and managed.popen.stdin is not None:
            line = REMOTE_SIGNAL_LINES.get(number, b"TERM\n")
            with contextlib.suppress(OSError):  # BrokenPipeError: the session just ended
                managed.popen.stdin.write(line)
                managed.popen.stdin.flush()
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(managed.popen.pid, number)  # the child's session: it and anything it started

    @staticmethod
    def _kill_local(managed: ManagedProcess) -> None:
        if managed.popen is not None and managed.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(managed.popen.pid, signal.SIGKILL)

    @staticmethod
    def _close_control(managed: ManagedProcess) -> None:
        if managed.popen is not None and managed.popen.stdin is not None:
            with contextlib.suppress(OSError):
                managed.popen.stdin.close()

    @staticmethod
    def _wait(group: list[ManagedProcess], deadline: float) -> None:
        for managed in group:
            if managed.popen is None:
                continue
            with contextlib.suppress(subprocess.TimeoutExpired):
                managed.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
