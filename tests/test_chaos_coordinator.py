"""``dvc-cluster chaos --kill coordinator``: a real cluster's coordinator killed with SIGKILL, and every
service it started gone within the deadline (issue contract: none alive after 10 s)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from disastervc.services.coordinator.orphans import ORPHAN_DEADLINE_S, alive, up_arguments


def test_up_arguments_drop_only_the_chaos_options():
    argv = ["--kill", "coordinator", "--scene", "tiny", "--warmup-s=3", "--interval-s", "2", "--run-dir", "r",
            "--quiet"]
    assert up_arguments(argv) == ["--scene", "tiny", "--run-dir", "r", "--quiet"]


def test_no_service_outlives_a_killed_coordinator(tmp_path: Path):
    run_dir = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, "-m", "disastervc.services.coordinator", "chaos", "--kill", "coordinator", "--scene", "tiny",
         "--total-env-steps", "1000000", "--run-dir", str(run_dir), "--warmup-s", "0", "--quiet",
         "--eval-episodes", "0"], capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stdout + done.stderr
    report = (run_dir / "chaos.md").read_text()
    assert "no service outlived the coordinator" in report
    rows = [line.split("|") for line in report.splitlines() if line.startswith("| ") and "pid" not in line]
    names = {row[1].strip() for row in rows}
    assert {"replay", "learner", "actor0", "actor1"} <= names
    for row in rows:
        assert float(row[3]) <= ORPHAN_DEADLINE_S
        assert not alive(int(row[2]))


def test_the_coordinator_kill_must_be_the_only_fault(tmp_path: Path):
    done = subprocess.run(
        [sys.executable, "-m", "disastervc.services.coordinator", "chaos", "--kill", "coordinator", "--kill", "actor0",
         "--scene", "tiny", "--run-dir", str(tmp_path / "r")], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "must be the only --kill" in done.stderr
