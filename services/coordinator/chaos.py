"""Bounded fault injection for ``dvc-cluster chaos``: while a run trains, kill -9 an actor, the learner
and the replay in turn, then SIGTERM the replay (a clean exit 0 that the coordinator must still answer
with a restart), and report what was injected, what recovered and what was lost.

A target is a process name, optionally with the signal: ``replay:TERM``; the default signal is KILL.
The target ``flood`` is no process: a second identity connects to the replay's batch endpoint and sends
``FLOOD_REQUESTS`` batch requests without ever reading a reply (as a hostile or broken learner would);
the report gives the real learner's update rate in the windows before and after it."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from disastervc.common.telemetry.metrics import LEARNER_UPDATES
from disastervc.services.coordinator.scrape import parse_samples, scrape_text, total

DEFAULT_TARGETS = ("actor0", "learner", "replay", "replay:TERM")
FLOOD = "flood"
FLOOD_REQUESTS = 100_000
RATE_WINDOW_S = 5.0
"""Seconds over which the learner's update rate is measured before and after a flood."""
SIGNALS = {"KILL": signal.SIGKILL, "TERM": signal.SIGTERM}


def parse_target(target: str) -> tuple[str, str]:
    """``"replay:TERM"`` -> ``("replay", "TERM")``; ``"learner"`` -> ``("learner", "KILL")``."""
    name, _, signal_name = target.partition(":")
    if name == FLOOD and not signal_name:
        return FLOOD, "FLOOD"
    signal_name = signal_name or "KILL"
    if not name or signal_name not in SIGNALS:
        raise ValueError(f"fault target {target!r}: expected NAME or NAME:SIGNAL with SIGNAL one of {sorted(SIGNALS)}")
    return name, signal_name


@dataclass
class Injection:
    at_s: float
    process: str
    pid: int
    updates_before: float
    signal_name: str = "KILL"
    recovered_after_s: float | None = None
    rates: tuple[float, float] | None = None
    """A flood's: the learner's updates per second over the window before it and the window after."""


@dataclass
class FaultInjector:
    """Signals each of ``targets`` (SIGKILL unless it names another), ``interval_s`` apart, after
    ``warmup_s``; then waits for the learner's update count to grow again (recovery)."""

    run_dir: Path
    targets: tuple[str, ...] = DEFAULT_TARGETS
    warmup_s: float = 20.0
    interval_s: float = 20.0
    injections: list[Injection] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)

    def start(self) -> threading.Thread:
        for target in self.targets:
            parse_target(target)  # a typo fails now, not after the warmup
        thread = threading.Thread(target=self._run, name="fault-injector", daemon=True)
        thread.start()
        return thread

    def stop(self) -> None:
        self._stop.set()

    def _processes(self) -> dict[str, Any]:
        path = self.run_dir / "processes.json"
        return json.loads(path.read_text()) if path.is_file() else {}

    def _learner_updates(self) -> float:
        learner = self._processes().get("learner")
        text = scrape_text(learner.get("metrics_host", "127.0.0.1"), learner["metrics_port"]) if learner else None
        return total(parse_samples(text), LEARNER_UPDATES.name) if text else -1.0

    def _run(self) -> None:
        started = time.monotonic()
        if self._stop.wait(self.warmup_s):
            return
        for target in self.targets:
            name, signal_name = parse_target(target)
            if name == FLOOD:
                flood = self._flood(started)
                if flood is not None:
                    self.injections.append(flood)
                if self._stop.wait(self.interval_s):
                    return
                continue
            process = self._processes().get(name)
            if process is None or process["pid"] is None:
                continue
            injection = Injection(at_s=time.monotonic() - started, process=name, pid=process["pid"],
                                  updates_before=self._learner_updates(), signal_name=signal_name)
            try:
                os.kill(process["pid"], SIGNALS[signal_name])
            except ProcessLookupError:
                continue
            self.injections.append(injection)
            self._await_recovery(injection, started)
            if self._stop.wait(self.interval_s):
                return

    def _update_rate(self) -> float:
        """The learner's updates per second over the next RATE_WINDOW_S (or until the run stops)."""
        first, began = self._learner_updates(), time.monotonic()
        self._stop.wait(RATE_WINDOW_S)
        return max(self._learner_updates() - first, 0.0) / max(time.monotonic() - began, 1e-9)

    def _flood(self, started: float) -> Injection | None:
        """FLOOD_REQUESTS batch requests from a DEALER of its own that never reads (bounded: the sends
        do not block; what libzmq cannot queue is dropped), between two rate windows; None if the run
        ended before the flood could be measured."""
        import zmq

        from disastervc.common.wire.protocol import encode
        from disastervc.common.wire.sockets import send_message

        before = self._update_rate()
        if self._stop.is_set():
            return None
        injection = Injection(at_s=time.monotonic() - started, process=FLOOD, pid=os.getpid(),
                              updates_before=self._learner_updates(), signal_name="FLOOD")
        endpoint = json.loads((self.run_dir / "config.json").read_text())["cluster"]["batches"]
        context = zmq.Context()
        dealer = context.socket(zmq.DEALER)
        try:
            dealer.connect(endpoint)
            for seq in range(1, FLOOD_REQUESTS + 1):
                send_message(dealer, encode("batch_request", {}, {"batch_size": 150, "held": []}, seq, "flooder"),
                             zmq.NOBLOCK)
        finally:
            dealer.close(linger=0)
            context.term()
        self._await_recovery(injection, started)
        injection.rates = (before, self._update_rate())
        return injection

    def _await_recovery(self, injection: Injection, started: float) -> None:
        """Recovered once the learner (restarted, resumed) makes updates beyond those before the fault."""
        while not self._stop.wait(1.0):
            updates = self._learner_updates()
            if updates > injection.updates_before >= 0 or (injection.process == "learner" and updates > 0
                                                          and injection.updates_before < 0):
                injection.recovered_after_s = time.monotonic() - started - injection.at_s
                return


def chaos_report(injections: list[Injection], summary: dict[str, Any]) -> str:
    """What was injected, what recovered and what was lost, as a Markdown table and lines."""
    lines = ["| t (s) | process | signal | pid | recovered after (s) |", "|---:|---|---|---:|---:|"]
    for item in injections:
        recovered = f"{item.recovered_after_s:.1f}" if item.recovered_after_s is not None else "NOT RECOVERED"
        what = f"{FLOOD_REQUESTS:,} batch requests" if item.process == FLOOD else f"SIG{item.signal_name}"
        lines.append(f"| {item.at_s:.1f} | {item.process} | {what} | {item.pid} | {recovered} |")
    lines += [f"flood: the learner made {before:.2f} updates/s in the {RATE_WINDOW_S:g} s before it and {after:.2f} "
              f"in the {RATE_WINDOW_S:g} s after ({after / before:.0%} of before)" if before > 0 else
              f"flood: the learner made {after:.2f} updates/s after it (none measured before)"
              for before, after in (item.rates for item in injections if item.rates is not None)]
    lines += [
        "",
        f"restarts: {summary.get('restarts', {})}",
        f"trajectory batches sent {summary.get('trajectory_batches_sent', 0)}, received "
        f"{summary.get('trajectory_batches_received', 0)}, rejected {summary.get('trajectory_batches_rejected', 0)}, "
        f"in flight at the stop {summary.get('batches_in_flight_at_stop', 0)}, lost "
        f"{summary.get('batches_lost', 0)} (with a killed replay), held by a replay that restarted "
        f"{summary.get('replay_batches_lost_held', 0)}",
        f"learner updates at the end: {summary.get('updates', 0)}, weight version {summary.get('weight_version', 0)}",
    ]
    return "\n".join(lines)
