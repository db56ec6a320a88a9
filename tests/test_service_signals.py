"""The signal policy of the commands not covered elsewhere: a service by hand says at once what its
stop does, and dvc-experiment stops without a traceback."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

from click.testing import CliRunner
from polling import wait_for

from disastervc.common.training.checkpoint import latest_checkpoint
from disastervc.services.coordinator.cluster import free_port
from disastervc.services.experiment import cli as experiment_cli


def test_a_learner_by_hand_says_what_its_stop_does_and_checkpoints(tmp_path: Path):
    run_dir, log_file = tmp_path / "run", tmp_path / "learner.log"
    with subprocess.Popen([sys.executable, "-m", "disastervc.services.learner", "--scene", "tiny",
                           "--run-dir", str(run_dir), "--log-file", str(log_file),
                           "--batches", f"tcp://127.0.0.1:{free_port()}", "--weights", f"tcp://127.0.0.1:{free_port()}"],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) as process:
        try:
            # the service logs this line once its signal handlers are in place and it is running
            wait_for(lambda: (log_file.is_file() and "learner drl-disastervc on cpu" in log_file.read_text())
                     or process.poll() is not None, 120, "the learner to start")
            process.send_signal(signal.SIGTERM)
            _, stderr = process.communicate(timeout=60)
        finally:
            process.kill()
    assert process.returncode == 0, stderr[-2000:]
    assert "SIGTERM: stopping the learner: a last checkpoint, then exit" in stderr
    assert latest_checkpoint(run_dir / "checkpoints") is not None


def test_dvc_experiment_interrupted_says_where_the_runs_are(tmp_path: Path, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(experiment_cli, "run_experiment", interrupted)
    result = CliRunner().invoke(experiment_cli.main, ["main", "--out", str(tmp_path)])
    assert result.exit_code == 130, result.output
    assert f"interrupted: no report written; the training runs so far are in {tmp_path / 'runs'}" in result.output
    assert signal.getsignal(signal.SIGTERM) is not signal.default_int_handler  # put back as it was
