"""``dvc-train`` as a person uses it: one run per run directory, one-line errors, signals that lose nothing."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from click.testing import CliRunner
from polling import wait_for

from disastervc.common.training.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from disastervc.common.training.run_dir import RunDirError, claim_run_dir
from disastervc.common.training.summary import SUMMARY_KEYS
from disastervc.services.trainer.cli import main

TINY = ("--scene", "tiny", "--eval-episodes", "1", "--quiet", "--actors", "1")


def _train(run_dir: Path, *args: str, steps: int = 100):
    return CliRunner().invoke(main, [*TINY, "--total-env-steps", str(steps), "--run-dir", str(run_dir), *args])


def _assert_usage_error(result, *fragments: str) -> None:
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in result.output, result.output


def test_a_second_run_into_the_same_folder_is_refused_until_told(tmp_path: Path):
    run_dir = tmp_path / "run"
    assert _train(run_dir).exit_code == 0
    first = load_checkpoint(latest_checkpoint(run_dir / "checkpoints"))
    _assert_usage_error(_train(run_dir), "is not empty", "--resume", "--overwrite")
    assert load_checkpoint(latest_checkpoint(run_dir / "checkpoints"))["env_steps"] == first["env_steps"]

    resumed = _train(run_dir, "--resume", steps=2 * first["env_steps"])
    assert resumed.exit_code == 0, resumed.output
    assert load_checkpoint(run_dir / "checkpoints" / "latest.pth")["env_steps"] > first["env_steps"]

    replaced = _train(run_dir, "--overwrite")
    assert replaced.exit_code == 0, replaced.output
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["env_steps"] == first["env_steps"] and summary["stopped_by"] == "budget"
    assert set(SUMMARY_KEYS) <= set(summary)  # the schema dvc-cluster up writes too
    assert summary["checkpoint"] == str(run_dir.resolve() / "checkpoints" / "latest.pth")
    assert summary["evaluation"]["episodes"] == 1 and summary["evaluation"]["greedy"] is False
    assert summary["evaluation"]["zeta"] == summary["zeta"] and summary["scene"] == "tiny"
    assert summary["evaluation_greedy"]["episodes"] == 1 and summary["evaluation_greedy"]["greedy"] is True
    assert "greedy evaluation: zeta" in replaced.output
    assert len(list((run_dir / "tb").iterdir())) == 1, "the replaced run's TensorBoard events are gone"


def test_run_dir_errors_say_what_to_do(tmp_path: Path):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    _assert_usage_error(_train(a_file), "is a file, not a directory")
    _assert_usage_error(_train(tmp_path / "empty", "--resume"), "no checkpoints/latest.pth", "drop --resume")
    _assert_usage_error(_train(tmp_path / "x", "--resume", "--overwrite"), "pass one of them")


def test_overwrite_removes_only_what_a_run_writes(tmp_path: Path):
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "summary.json").write_text("{}")
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(RunDirError, match="notes.txt"):
        claim_run_dir(tmp_path, resume=False, overwrite=True)
    assert (tmp_path / "notes.txt").read_text() == "mine"
    assert not (tmp_path / "checkpoints").exists() and not (tmp_path / "summary.json").exists()


def test_latest_is_this_runs_checkpoint_and_cleanup_leaves_higher_numbers_alone(tmp_path: Path):
    folder = tmp_path / "checkpoints"
    for update in (40, 41, 42):
        save_checkpoint(folder, update, {"run": "old"})
    for update in (6, 7, 8, 9):
        save_checkpoint(folder, update, {"run": "new"})
    assert load_checkpoint(latest_checkpoint(folder))["run"] == "new"
    names = sorted(p.name for p in folder.iterdir() if p.name.startswith("update-"))
    assert names == [f"update-{n:09d}.pth" for n in (7, 8, 9, 40, 41, 42)]


@pytest.mark.parametrize("number", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_checkpoints_evaluates_and_writes_the_summary(tmp_path: Path, number: int):
    run_dir = tmp_path / "run"
    process = subprocess.Popen([sys.executable, "-m", "disastervc.services.trainer.cli", *TINY,
                                "--total-env-steps", "100000000", "--run-dir", str(run_dir)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # config.json is written once the run has started, after the signal handlers are in place
        wait_for(lambda: (run_dir / "config.json").is_file() or process.poll() is not None, 120, "the run to start")
        process.send_signal(number)
        stdout, stderr = process.communicate(timeout=120)
    finally:
        process.kill()
    assert process.returncode == 130, stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["stopped_by"] == signal.Signals(number).name
    assert "zeta" in summary["evaluation"]
    assert load_checkpoint(latest_checkpoint(run_dir / "checkpoints"))["env_steps"] == summary["env_steps"]
    assert "stopping after this round" in stderr and "Traceback" not in stderr
    assert "--resume continues the run" in stderr


def test_a_second_signal_stops_at_once_without_the_evaluation(tmp_path: Path):
    run_dir = tmp_path / "run"
    seen: list[str] = []
    # 2,000 evaluation episodes take seconds: the second signal lands during the evaluation even on an idle
    # machine (with 20, the whole stop could end first, and the second SIGINT then met the default handler)
    with subprocess.Popen([sys.executable, "-m", "disastervc.services.trainer.cli", *TINY, "--eval-episodes", "2000",
                           "--total-env-steps", "100000000", "--run-dir", str(run_dir)],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as process:
        reader = threading.Thread(target=lambda: seen.extend(iter(lambda: process.stderr.read(1), "")), daemon=True)
        reader.start()
        try:
            wait_for(lambda: (run_dir / "config.json").is_file() or process.poll() is not None, 120, "the run")
            process.send_signal(signal.SIGINT)
            # a second signal sent before the first is handled would merge with it: wait for the first's answer
            wait_for(lambda: "stopping after this round" in "".join(seen) or process.poll() is not None, 60,
                     "the first signal's answer")
            process.send_signal(signal.SIGINT)
            process.wait(timeout=120)
            reader.join(timeout=10)
        finally:
            process.kill()
    stderr = "".join(seen)
    assert process.returncode == 130, stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["stopped_by"] == "SIGINT" and summary["evaluation"] == {}
    assert load_checkpoint(latest_checkpoint(run_dir / "checkpoints"))["env_steps"] == summary["env_steps"]
    assert "Traceback" not in stderr
