"""Supervision: children die with their coordinator (kill -9 included), SIGHUP stops it cleanly, a
replay or learner that exits 0 while the run goes on is restarted, and a run whose env steps stop
moving is failed by the watchdog."""

from __future__ import annotations

import datetime
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from polling import alive, reap

from disastervc.common.cluster.config import ClusterConfig
from disastervc.common.training.summary import TRANSPORT_KEYS
from disastervc.services.coordinator.scrape import ClusterView
from disastervc.services.coordinator.supervisor import ProcessSpec, StallWatchdog, Supervisor
from disastervc.services.runtime import (
    COORDINATOR_PID_ENV,
    ORPHAN_EXIT_S,
    PARENT_POLL_S,
    StopSignal,
    watch_coordinator,
)

COORDINATOR = """
import sys
from pathlib import Path
from disastervc.services.coordinator.supervisor import ProcessSpec, Supervisor
from disastervc.services.runtime import StopSignal

folder = Path(sys.argv[1])
sleeper = (sys.executable, "-c", sys.argv[2] if len(sys.argv) > 2 else "import time; time.sleep(120)")
specs = [ProcessSpec(name, service, sleeper, folder / f"{name}.stdout", 0)
         for name, service in (("replay", "replay"), ("actor0", "actor"))]
stop = StopSignal().install()
supervisor = Supervisor(specs, restart_budget=0, restart_backoff_s=1.0, pid_file=folder / "processes.json")
supervisor.start_all()
while not stop.wait(0.1):
    supervisor.poll()
supervisor.stop(("actor", "replay"), timeout_s=5.0)
print("stopped by", stop.signal_name, flush=True)
"""


def wait_for(predicate, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.1)
    return predicate()


STUBBORN_SERVICE = """
import time
from disastervc.services.runtime import StopSignal
stop = StopSignal().install()  # SIGTERM now only asks for a stop, which this process never reads
print("up", flush=True)
while True:
    time.sleep(0.1)
"""


@pytest.fixture
def coordinator(tmp_path: Path, request):
    """A coordinator process supervising a replay and an actor (sleepers, or the code of the test's
    ``children`` mark); yields it and their pids."""
    script = tmp_path / "coordinator.py"
    script.write_text(COORDINATOR)
    marker = request.node.get_closest_marker("children")
    code = [marker.args[0]] if marker else []
    process = subprocess.Popen([sys.executable, str(script), str(tmp_path), *code], stdout=subprocess.PIPE,
                               text=True)
    pid_file = tmp_path / "processes.json"
    children: list[int] = []
    try:
        def pids() -> list[int | None]:
            return [entry["pid"] for entry in json.loads(pid_file.read_text()).values()] if pid_file.is_file() else []

        assert wait_for(lambda: len(pids()) == 2 and None not in pids(), 60)
        children = [pid for pid in pids() if pid is not None]
        assert all(alive(pid) for pid in children)
        yield process, children
    finally:
        reap(process, children)


def test_children_die_when_the_coordinator_is_killed(coordinator):
    process, children = coordinator
    process.kill()  # kill -9: no handler runs, no cleanup
    process.wait(timeout=30)
    assert wait_for(lambda: not any(alive(pid) for pid in children), 20), "children outlived their coordinator"


@pytest.mark.children(STUBBORN_SERVICE)
def test_a_service_whose_stop_hangs_is_ended_within_the_orphan_deadline(coordinator, tmp_path: Path):
    """The children take SIGTERM as a stop request and never stop: the watch of their coordinator ends
    them within ORPHAN_EXIT_S of its kill -9, and their logs say why and where they were."""
    process, children = coordinator
    assert wait_for(lambda: all("up" in (tmp_path / f"{name}.stdout").read_text() for name in ("replay", "actor0")),
                    60)
    process.kill()
    process.wait(timeout=30)
    killed = time.monotonic()
    assert wait_for(lambda: not any(alive(pid) for pid in children), ORPHAN_EXIT_S + 5), \
        "a stuck service outlived its coordinator"
    assert time.monotonic() - killed >= ORPHAN_EXIT_S - 1  # the stop was asked for first, then waited for
    for name in ("replay", "actor0"):
        text = (tmp_path / f"{name}.stdout").read_text()
        assert f"the coordinator (pid {process.pid}) is gone: stopping" in text
        timeout = f"Timeout ({datetime.timedelta(seconds=ORPHAN_EXIT_S)})!"  # faulthandler's H:MM:SS, then the stacks
        assert timeout in text and "most recent call first" in text


def test_the_coordinator_watch_is_only_for_a_child_of_the_named_coordinator(monkeypatch):
    stop = StopSignal()
    monkeypatch.delenv(COORDINATOR_PID_ENV, raising=False)
    assert not watch_coordinator(stop)
    monkeypatch.setenv(COORDINATOR_PID_ENV, str(os.getppid() + 1))  # started through a wrapper
    assert not watch_coordinator(stop) and COORDINATOR_PID_ENV not in os.environ  # not passed on either
    monkeypatch.setenv(COORDINATOR_PID_ENV, "not-a-pid")
    assert not watch_coordinator(stop)
    monkeypatch.setenv(COORDINATOR_PID_ENV, str(os.getppid()))
    assert watch_coordinator(stop) and COORDINATOR_PID_ENV not in os.environ
    assert not stop.is_set()  # the parent lives
    time.sleep(2 * PARENT_POLL_S)
    assert not stop.is_set()


def test_sighup_stops_the_coordinator_like_sigterm(coordinator):
    process, children = coordinator
    process.send_signal(signal.SIGHUP)  # the terminal or SSH session went away
    out, _ = process.communicate(timeout=30)
    assert process.returncode == 0 and "stopped by SIGHUP" in out
    assert not any(alive(pid) for pid in children)


def test_a_replay_that_exits_0_while_the_run_goes_on_is_restarted(tmp_path: Path):
    quits = (sys.executable, "-c", "pass")
    specs = [ProcessSpec("replay", "replay", quits, tmp_path / "replay.stdout", 0),
             ProcessSpec("actor0", "actor", quits, tmp_path / "actor0.stdout", 0)]
    supervisor = Supervisor(specs, restart_budget=2, restart_backoff_s=0.05)
    supervisor.start_all()
    failed: list[str] = []
    for _ in range(600):  # bounded: 60 s
        failed = supervisor.poll()
        if failed:
            break
        time.sleep(0.1)
    replay, actor = supervisor.processes["replay"], supervisor.processes["actor0"]
    assert failed == ["replay"]  # restarted within its budget, then failed: never left stopped unnoticed
    assert replay.restarts == 2 and replay.exit_codes == [0, 0, 0] and len(replay.pids) == 3
    assert actor.finished and actor.restarts == 0  # an actor may finish on its own
    supervisor.stop(("actor", "replay"), timeout_s=5.0)


def test_the_watchdog_fails_a_run_whose_env_steps_stop_moving():
    now = [0.0]
    watchdog = StallWatchdog(30.0, clock=lambda: now[0])
    assert not watchdog.stalled(0)
    now[0] = 29.0
    assert not watchdog.stalled(0)
    now[0] = 30.0
    assert watchdog.stalled(0)  # never stepped since the start
    assert not watchdog.stalled(150)
    now[0] = 59.0
    assert not watchdog.stalled(150)
    now[0] = 60.5
    assert watchdog.stalled(150)
    with pytest.raises(ValueError, match="timeout_s must be > 0"):
        StallWatchdog(0.0)
    assert ClusterConfig(stall_timeout_s=12.5).stall_timeout_s == 12.5
    for bad in (0.0, float("inf"), True):
        with pytest.raises(ValueError, match="cluster.stall_timeout_s must be a finite number of seconds > 0"):
            ClusterConfig(stall_timeout_s=bad)
    with pytest.raises(ValueError, match="cluster.republish_interval_s must be a finite number"):
        ClusterConfig(republish_interval_s=float("inf"))


@pytest.mark.slow
def test_kill_9_of_a_training_coordinator_leaves_no_service_running(tmp_path: Path):
    """A real `dvc-cluster up`: once its replay, learner and actor run, kill -9 of the coordinator; every
    one of them is gone soon after (the services stop on the SIGTERM the kernel sends them)."""
    run_dir = tmp_path / "run"
    coordinator = subprocess.Popen(
        [sys.executable, "-m", "disastervc.services.coordinator", "up", "--scene", "tiny", "--actors", "1",
         "--total-env-steps", "10000000", "--run-dir", str(run_dir), "--eval-episodes", "0", "--quiet"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
    pid_file = run_dir / "processes.json"
    services: list[int] = []
    try:
        def started() -> bool:
            entries = json.loads(pid_file.read_text()).values() if pid_file.is_file() else []
            services[:] = [entry["pid"] for entry in entries if entry["pid"] is not None]
            return len(services) == 3 and all(alive(pid) for pid in services)

        assert wait_for(started, 120), "the replay, the learner and the actor did not all start"
        assert wait_for(lambda: (run_dir / "logs" / "actor0.log").is_file()
                        and "weights version" in (run_dir / "logs" / "actor0.log").read_text(), 120)
        coordinator.kill()
        coordinator.wait(timeout=30)
        assert wait_for(lambda: not any(alive(pid) for pid in services), 30), survivors(run_dir, services)
    finally:
        reap(coordinator, services)


def survivors(run_dir: Path, pids: list[int]) -> str:
    """Which services outlived the coordinator, their process state and the end of their logs."""
    names = {entry["pid"]: name for name, entry in json.loads((run_dir / "processes.json").read_text()).items()}
    lines = ["services outlived the coordinator:"]
    for pid in pids:
        if alive(pid):
            name = names.get(pid, "?")
            status = [line for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                      if line.startswith(("State", "SigBlk", "SigCgt", "PPid"))]
            log = run_dir / "logs" / f"{name}.log"
            lines += [f"{name} (pid {pid}): {'; '.join(status)}", log.read_text()[-2000:] if log.is_file() else ""]
    return "\n".join(lines)


def scrape(**counters: float) -> dict:
    return {name: [({}, value)] for name, value in counters.items()}


def test_the_transport_account_counts_only_refused_trajectories_and_what_a_restarted_replay_held():
    view = ClusterView()
    view.update("actor0", scrape(dvc_trajectory_batches_sent_total=12))
    view.update("learner", scrape(dvc_messages_rejected_total=5))  # batches the learner refused: not trajectories
    view.update("replay", scrape(dvc_trajectory_batches_received_total=7, dvc_trajectory_batches_rejected_total=1,
                                 dvc_messages_rejected_total=3, dvc_replay_occupancy_batches=4))
    view.update("replay", scrape(dvc_trajectory_batches_received_total=1, dvc_replay_occupancy_batches=1))  # restarted
    assert view.transport() == {"trajectory_batches_sent": 12, "trajectory_batches_received": 8,
                                "trajectory_batches_rejected": 1, "batches_in_flight_at_stop": 0,
                                "batches_unsent_at_stop": 0, "batches_lost": 3, "replay_batches_lost_held": 4,
                                "replay_batches_held_at_stop": 1}
    assert set(view.transport()) == set(TRANSPORT_KEYS)


def test_batches_that_reach_the_replay_as_the_run_stops_are_in_flight_not_lost():
    view = ClusterView()
    view.update("actor0", {"dvc_trajectory_batches_sent_total": [({}, 20)],
                           "dvc_trajectory_batches_dropped_total": [({"reason": "stopped"}, 1)]})
    view.update("replay", scrape(dvc_trajectory_batches_received_total=9, dvc_trajectory_batches_rejected_total=1,
                                 dvc_trajectory_batches_in_flight_at_stop_total=10, dvc_replay_occupancy_batches=8))
    transport = view.transport()
    assert transport["batches_in_flight_at_stop"] == 10 and transport["batches_lost"] == 0
    assert transport["batches_unsent_at_stop"] == 1 and transport["replay_batches_held_at_stop"] == 8
