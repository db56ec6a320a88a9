"""Child processes of a run: start, watch, restart with backoff within a budget, stop in order.

Children run in their own sessions, so a Ctrl-C in the terminal reaches only the coordinator, which
then stops them in a chosen order (actors, learner, replay): SIGTERM, then SIGKILL after a timeout.

A process on another host is its local ``ssh`` child (``ProcessSpec.remote``): it is signalled
through the SSH session, by the lines ``TERM`` / ``KILL`` on its stdin that the remote wrapper
(:data:`disastervc.services.coordinator.hosts.REMOTE_WRAPPER`) turns into signals; killing the
local ssh closes that stdin, and the wrapper then stops the remote process too.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)
REMOTE_KILL_WAIT_S = 2.0
"""After asking a remote process to SIGKILL, how long its ssh gets to report the exit."""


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


class Supervisor:
    """Starts the processes of ``specs``; ``poll()`` restarts crashed ones; ``stop()`` ends them all."""

    def __init__(self, specs: list[ProcessSpec], restart_budget: int, restart_backoff_s: float,
                 on_restart=None, pid_file: Path | None = None) -> None:  # noqa: ANN001 - callable(service)
        self.processes = {spec.name: ManagedProcess(spec) for spec in specs}
        self.pid_file = pid_file
        self.restart_budget = restart_budget
        self.restart_backoff_s = restart_backoff_s
        self.on_restart = on_restart

    def start_all(self) -> None:
        for managed in self.processes.values():
            self._start(managed)

    def _start(self, managed: ManagedProcess) -> None:
        spec = managed.spec
        spec.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(spec.log_path, "ab") as log_file:
            argv = list(spec.argv) + (list(spec.restart_extra) if managed.restarts else [])
            # a remote process's stdin is the control channel of its wrapper (TERM / KILL, EOF)
            managed.popen = subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT,
                                             stdin=subprocess.PIPE if spec.remote else subprocess.DEVNULL,
                                             start_new_session=True, cwd=spec.cwd,
                                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
        managed.restart_at = None
        managed.pids.append(managed.popen.pid)
        where = f" on {spec.remote} via ssh" if spec.remote else ""
        log.info("started %s%s (pid %d): log %s", spec.name, where, managed.popen.pid, spec.log_path)
        self._write_pids()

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
                if code == 0:
                    managed.finished = True
                    continue
                if managed.restarts >= self.restart_budget:
                    failed.append(managed.spec.name)
                    continue
                delay = self.restart_backoff_s * 2 ** managed.restarts
                managed.restart_at = now + delay
                log.warning("%s exited with %d; restart %d/%d in %.1f s", managed.spec.name, code,
                            managed.restarts + 1, self.restart_budget, delay)
            if managed.restart_at is not None and now >= managed.restart_at:
                managed.restarts += 1
                self._start(managed)
                if self.on_restart is not None:
                    self.on_restart(managed.spec.service)
        return failed

    def running(self) -> int:
        return sum(m.popen is not None and m.popen.poll() is None for m in self.processes.values())

    def stop(self, order: tuple[str, ...], timeout_s: float) -> None:
        """SIGTERM the services of each kind in ``order`` (waiting for each kind), SIGKILL stragglers;
        every child is gone when this returns."""
        deadline = time.monotonic() + timeout_s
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
            line = b"KILL\n" if number == signal.SIGKILL else b"TERM\n"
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
