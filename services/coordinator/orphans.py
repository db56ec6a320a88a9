"""``dvc-cluster chaos --kill coordinator``: kill -9 a running coordinator and check that no service
outlives it.

A coordinator cannot signal itself with SIGKILL and report afterwards, so this fault runs from outside:
the chaos command starts ``dvc-cluster up`` with the same options as a child process, waits until the
run trains (the learner has made an update, or ``warmup_s`` passed), kills that child with SIGKILL (no
handler of it runs) and watches the service pids it had listed in RUN_DIR/processes.json. Each must be
gone within ``ORPHAN_DEADLINE_S`` (the services hold PR_SET_PDEATHSIG and a parent watch, see
:mod:`~disastervc.services.coordinator.supervisor`); one that is not is reported, then killed so the
check leaves nothing behind."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from disastervc.common.telemetry.metrics import LEARNER_UPDATES
from disastervc.services.coordinator.scrape import parse_samples, scrape_text, total

COORDINATOR = "coordinator"
ORPHAN_DEADLINE_S = 10.0
"""How long the services may outlive a killed coordinator (issue contract: none alive after 10 s)."""
START_TIMEOUT_S = 300.0
"""How long the child coordinator may take to list its processes and train before the check gives up."""
CHAOS_ONLY_OPTIONS = ("--kill", "--warmup-s", "--interval-s")


@dataclass(frozen=True)
class ServiceFate:
    name: str
    pid: int
    gone_after_s: float | None
    """Seconds from the coordinator's SIGKILL until the pid was gone; None: still alive at the deadline."""


@dataclass(frozen=True)
class OrphanCheck:
    coordinator_pid: int
    trained_updates: float
    """The learner's update count when the coordinator was killed (-1: not scraped)."""
    fates: tuple[ServiceFate, ...]

    @property
    def survivors(self) -> list[ServiceFate]:
        return [fate for fate in self.fates if fate.gone_after_s is None]

    def report(self) -> str:
        lines = [f"kill -9 of the coordinator (pid {self.coordinator_pid}) after {self.trained_updates:g} learner "
                 "updates", "", "| process | pid | gone after (s) |", "|---|---:|---:|"]
        for fate in self.fates:
            gone = f"{fate.gone_after_s:.1f}" if fate.gone_after_s is not None else \
                f"STILL ALIVE after {ORPHAN_DEADLINE_S:g} s (killed by the check)"
            lines.append(f"| {fate.name} | {fate.pid} | {gone} |")
        verdict = (f"no service outlived the coordinator by more than {ORPHAN_DEADLINE_S:g} s"
                   if not self.survivors else
                   f"{len(self.survivors)} service(s) outlived the coordinator: "
                   + ", ".join(fate.name for fate in self.survivors))
        return "\n".join([*lines, "", verdict])


def up_arguments(chaos_argv: list[str]) -> list[str]:
    """The ``dvc-cluster chaos`` arguments (after the subcommand) without the chaos-only options, for
    ``dvc-cluster up``."""
    out: list[str] = []
    skip_value = False
    for arg in chaos_argv:
        if skip_value:
            skip_value = False
            continue
        name = arg.split("=", 1)[0]
        if name in CHAOS_ONLY_OPTIONS:
            skip_value = "=" not in arg
            continue
        out.append(arg)
    return out


def alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie, exited but not yet reaped by its new parent, counts as gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True
    return stat.rsplit(")", 1)[-1].split()[0] != "Z"


def _services(run_dir: Path) -> dict[str, dict]:
    path = run_dir / "processes.json"
    try:
        listed = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return {name: entry for name, entry in listed.items() if isinstance(entry, dict) and entry.get("pid")}


def _learner_updates(services: dict[str, dict]) -> float:
    learner = services.get("learner")
    if learner is None or not learner.get("metrics_port"):
        return -1.0
    text = scrape_text(learner.get("metrics_host") or "127.0.0.1", learner["metrics_port"])
    return total(parse_samples(text), LEARNER_UPDATES.name) if text else -1.0


def check_coordinator_kill(up_args: list[str], run_dir: Path, warmup_s: float) -> OrphanCheck:
    """Start ``dvc-cluster up up_args``, kill -9 it once it trains, and watch its services die.

    Raises RuntimeError when the child ends or fails to train within START_TIMEOUT_S (its log is in
    RUN_DIR/logs)."""
    command = [sys.executable, "-m", "disastervc.services.coordinator", "up", *up_args]
    child = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        started = time.monotonic()
        services: dict[str, dict] = {}
        updates = -1.0
        while True:
            if child.poll() is not None:
                raise RuntimeError(f"dvc-cluster up exited with {child.returncode} before it could be killed; "
                                   f"see {run_dir / 'logs'}")
            if time.monotonic() - started > START_TIMEOUT_S:
                raise RuntimeError(f"dvc-cluster up did not train within {START_TIMEOUT_S:g} s; see {run_dir / 'logs'}")
            services = _services(run_dir)
            updates = _learner_updates(services)
            warmed_up = updates >= 0 and time.monotonic() - started >= max(warmup_s, 1.0)  # the learner answers
            if services and (updates > 0 or warmed_up):
                break
            time.sleep(0.5)
        pids = {name: int(entry["pid"]) for name, entry in services.items()}
        child.send_signal(signal.SIGKILL)
        killed_at = time.monotonic()
        child.wait()
        gone: dict[str, float] = {}
        while len(gone) < len(pids) and time.monotonic() - killed_at < ORPHAN_DEADLINE_S:
            for name, pid in pids.items():
                if name not in gone and not alive(pid):
                    gone[name] = time.monotonic() - killed_at
            time.sleep(0.1)
        fates = tuple(ServiceFate(name, pid, gone.get(name)) for name, pid in pids.items())
        for fate in fates:
            if fate.gone_after_s is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(fate.pid, signal.SIGKILL)
        return OrphanCheck(coordinator_pid=child.pid, trained_updates=updates, fates=fates)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
