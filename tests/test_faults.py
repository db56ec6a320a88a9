"""Faults for real: kill -9 of an actor, the learner and the replay during a run (`dvc-cluster chaos`),
and a checkpoint write that dies midway."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest
import torch

from disastervc.common.training import checkpoint as checkpoints
from disastervc.common.training.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint


@pytest.mark.slow
def test_killed_processes_are_restarted_and_training_goes_on(tmp_path):
    run_dir = tmp_path / "run"
    config = tmp_path / "chaos.toml"
    # checkpoints every few updates, so the restarted learner has one to resume from
    config.write_text("[train]\nenvs_per_actor = 2\ncheckpoint_every_updates = 3\n"
                      "[cluster]\nrestart_backoff_s = 0.5\n")
    result = subprocess.run(
        [sys.executable, "-m", "disastervc.services.coordinator", "chaos", "--config", str(config),
         "--scene", "tiny", "--total-env-steps", "6000", "--run-dir", str(run_dir), "--eval-episodes", "1",
         "--warmup-s", "12", "--interval-s", "3", "--quiet"],
        capture_output=True, text=True, timeout=280)
    assert result.returncode == 0, result.stderr[-3000:]
    report = (run_dir / "chaos.md").read_text()
    assert "NOT RECOVERED" not in report, report
    for name in ("actor0", "learner", "replay"):
        assert f"| {name} |" in report, report
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["restarts"]["actor0"] >= 1 and summary["restarts"]["learner"] >= 1
    assert summary["restarts"]["replay"] >= 1 and summary["failed"] == []
    # the learner resumed: its update count and weight version went on past the last checkpoint before
    # the kill, rather than starting again from 0
    learner = summary["processes"]["learner"]
    assert len(learner["pids"]) >= 2
    resumed = [(int(update), int(version)) for update, version in
               re.findall(r"resumed from \S+: update (\d+), weight version (\d+)",
                          (run_dir / "logs" / "learner.log").read_text())]
    assert resumed, "the restarted learner did not resume from a checkpoint"
    # checkpoints come every 3 updates, so a resumed learner starts at 3 or later, and went on from there
    assert all(update >= 3 and version >= 1 for update, version in resumed), resumed
    assert summary["updates"] > max(update for update, _ in resumed), (summary["updates"], resumed)
    assert summary["trajectory_batches_sent"] >= summary["trajectory_batches_received"] > 0


def run_chaos(tmp_path, config_text: str, env_steps: int, *faults: str):
    """``dvc-cluster chaos`` on the tiny scene with ``faults`` (its --kill, --warmup-s, ... flags); the
    run directory and its chaos.md report, after checking that the run ended well."""
    run_dir = tmp_path / "run"
    config = tmp_path / "chaos.toml"
    config.write_text(config_text)
    result = subprocess.run(
        [sys.executable, "-m", "disastervc.services.coordinator", "chaos", "--config", str(config),
         "--scene", "tiny", "--total-env-steps", str(env_steps), "--run-dir", str(run_dir), "--eval-episodes", "1",
         *faults, "--quiet"], capture_output=True, text=True, timeout=280)
    assert result.returncode == 0, result.stderr[-3000:]
    return run_dir, (run_dir / "chaos.md").read_text()


@pytest.mark.slow
def test_a_replay_stopped_by_sigterm_is_restarted_and_training_goes_on(tmp_path):
    """A service exits 0 on SIGTERM; one stopped by someone else while the run goes on is restarted
    like a crashed one, and the learner's updates go on past those made before."""
    run_dir, report = run_chaos(tmp_path, "[train]\nenvs_per_actor = 2\n[cluster]\nrestart_backoff_s = 0.5\n",
                                5000, "--kill", "replay:TERM", "--warmup-s", "12", "--interval-s", "3")
    assert "| replay | SIGTERM |" in report and "NOT RECOVERED" not in report, report
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["restarts"]["replay"] >= 1 and summary["failed"] == []
    assert summary["processes"]["replay"]["exit_codes"][0] == 0 and len(summary["processes"]["replay"]["pids"]) >= 2


def test_an_interrupted_checkpoint_write_never_replaces_the_last_good_one(tmp_path, monkeypatch):
    folder = tmp_path / "checkpoints"
    save_checkpoint(folder, 10, {"value": torch.ones(3)})
    good = latest_checkpoint(folder)

    def dies_midway(document, path):
        with open(path, "wb") as handle:
            handle.write(b"PK\x03\x04 half a zip file")
        raise OSError("disk full")

    monkeypatch.setattr(checkpoints.torch, "save", dies_midway)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(folder, 20, {"value": torch.zeros(3)})
    assert latest_checkpoint(folder) == good
    assert torch.equal(load_checkpoint(good)["value"], torch.ones(3))
    assert torch.equal(load_checkpoint(folder / "latest.pth")["value"], torch.ones(3))
    assert sorted(p.name for p in folder.iterdir()) == ["latest.pth", "update-000000010.pth"]


@pytest.mark.slow
def test_a_flood_of_batch_requests_leaves_the_learner_at_half_its_rate_or_more(tmp_path):
    """`dvc-cluster chaos --kill flood`: 100,000 batch requests from a second identity that never reads
    its replies; the real learner's update rate over the 5 s after stays within 50% of the 5 s before."""
    _, report = run_chaos(tmp_path, "[train]\nenvs_per_actor = 2\n", 15000, "--kill", "flood", "--warmup-s", "5",
                          "--interval-s", "1")
    assert "| flood | 100,000 batch requests |" in report and "NOT RECOVERED" not in report, report
    before, after = (float(rate) for rate in re.search(
        r"flood: the learner made ([\d.]+) updates/s in the 5 s before it and ([\d.]+)", report).groups())
    assert before > 0 and after >= 0.5 * before, report
