"""What a person's mistakes on the command line print: one line saying what to do, exit status 2 for
a usage error (1 for a port another process holds), and nothing started."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from disastervc.services.coordinator.cli import main as dvc_cluster
from disastervc.services.learner.cli import main as dvc_learner
from disastervc.services.replay.cli import main as dvc_replay
from disastervc.services.trainer.cli import main as dvc_train


def _assert_one_line_error(result, status: int, *fragments: str) -> None:
    assert result.exit_code == status, result.output
    assert "Traceback" not in result.output
    error_lines = [line for line in result.output.splitlines() if line.startswith("Error: ")]
    assert len(error_lines) == 1, result.output
    for fragment in fragments:
        assert fragment in error_lines[0], result.output


@pytest.mark.parametrize("args, fragments", [
    (["--set", "lr=abc"], ["--set: algo.lr: expected float, got str 'abc'"]),
    (["--set", "use_pc=maybe"], ["algo.use_pc: expected true or false"]),
    (["--set", "lrr=0.1"], ["--set lrr: no such algorithm setting; did you mean lr?"]),
    (["--param", "snr0=3"], ["--param snr0: no such simulator parameter; did you mean snr0_db?"]),
    (["--device", "cuda:x"], ["--device cuda:x: expected cpu, cuda or cuda:N"]),
])
def test_train_flag_errors(tmp_path: Path, args, fragments):
    run_dir = tmp_path / "run"
    result = CliRunner().invoke(dvc_train, ["--scene", "tiny", "--run-dir", str(run_dir), *args])
    _assert_one_line_error(result, 2, *fragments)
    assert "flags: flags" not in result.output and not run_dir.exists()


def test_cuda_without_cuda_fails_before_anything_starts(tmp_path: Path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    run_dir = tmp_path / "run"
    for command, args in ((dvc_train, []), (dvc_cluster, ["up", "--quiet"]), (dvc_learner, [])):
        result = CliRunner().invoke(command, [*args, "--scene", "tiny", "--run-dir", str(run_dir),
                                              "--device", "cuda"])
        _assert_one_line_error(result, 2, "--device cuda:", "use --device cpu, or install a CUDA build of torch")
        assert not run_dir.exists()  # no logs, no config: nothing started


@pytest.mark.parametrize("address, fragment", [
    ("http://127.0.0.1:5555", "the scheme must be tcp://, ipc://, inproc://, not http://"),
    ("tcp://127.0.0.1:99999", "a tcp address needs a host and a port from 1 to 65535"),
    ("tcp://127.0.0.1", "a tcp address needs a host and a port"),
])
def test_endpoint_errors_name_the_flag_and_the_problem(address: str, fragment: str):
    result = CliRunner().invoke(dvc_replay, ["--scene", "tiny", "--trajectories", address])
    _assert_one_line_error(result, 2, f"--trajectories = {address}", fragment)
    assert "CURVE" not in result.output


def test_a_file_as_run_dir_of_a_service(tmp_path: Path):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    result = CliRunner().invoke(dvc_learner, ["--scene", "tiny", "--run-dir", str(a_file)])
    _assert_one_line_error(result, 2, "is a file, not a directory")


@pytest.mark.parametrize("flag", ["--trajectories", "--metrics-port"])
def test_a_port_in_use_is_a_one_line_error(flag: str):
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        value = f"tcp://127.0.0.1:{port}" if flag == "--trajectories" else str(port)
        result = subprocess.run([sys.executable, "-m", "disastervc.services.replay", "--scene", "tiny", flag, value],
                                capture_output=True, text=True, timeout=120)
    assert result.returncode == 1, result.stderr[-2000:]
    assert "Traceback" not in result.stderr
    assert f"127.0.0.1:{port} is already in use" in result.stderr and "stop the process holding it" in result.stderr


def test_a_coordinator_metrics_port_in_use_is_a_one_line_error(tmp_path: Path):
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        result = subprocess.run([sys.executable, "-m", "disastervc.services.coordinator", "up", "--scene", "tiny",
                                 "--metrics-port", str(port), "--run-dir", str(tmp_path / "run"), "--quiet"],
                                capture_output=True, text=True, timeout=120)
    assert result.returncode == 1, result.stderr[-2000:]
    assert "Traceback" not in result.stderr
    assert f"--metrics-port {port} is already in use" in result.stderr
    assert not (tmp_path / "run" / "processes.json").exists()  # no process was started


def test_a_learner_by_hand_refuses_another_runs_checkpoints(tmp_path: Path):
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "latest.pth").write_bytes(b"an earlier run's")
    result = CliRunner().invoke(dvc_learner, ["--scene", "tiny", "--run-dir", str(tmp_path)])
    _assert_one_line_error(result, 2, "already holds a run", "pass --resume to continue it")


def test_check_device_with_cuda_takes_the_gpus_there_are(monkeypatch):
    from disastervc.common.config.loader import ConfigError
    from disastervc.common.training.settings import check_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    for device in ("cpu", "cuda", "cuda:0", "cuda:1"):
        check_device(device)
    with pytest.raises(ConfigError, match=r"--device cuda:2: this machine has 2 CUDA device\(s\), cuda:0 to cuda:1"):
        check_device("cuda:2")
