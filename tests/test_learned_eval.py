"""`dvc-eval` on a real checkpoint written by the trainer, and the errors a user can make with one."""

from __future__ import annotations

import json

from click.testing import CliRunner

from disastervc.common.training.checkpoint import latest_checkpoint
from disastervc.common.training.config import TrainConfig
from disastervc.common.training.serial import SerialTrainer
from disastervc.services.evaluator.cli import main as dvc_eval


def test_dvc_eval_scores_a_trained_checkpoint(tmp_path):
    config = TrainConfig(algo="impala", scene="tiny", total_env_steps=300, run_dir=str(tmp_path / "run"),
                         eval_episodes=0)
    SerialTrainer(config, show_progress=False).run()
    checkpoint = latest_checkpoint(tmp_path / "run" / "checkpoints")
    out = tmp_path / "eval.json"
    result = CliRunner().invoke(dvc_eval, ["--algo", "impala", "--checkpoint", str(checkpoint), "--scene", "tiny",
                                           "--episodes", "2", "--json", str(out), "--no-progress"])
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["algo"] == "impala" and report["episodes"] == 2 and len(report["per_episode"]) == 2
    for name in ("zeta", "sigma", "kappa", "xi", "energy_kj"):
        assert set(report[name]) == {"mean", "std"}
    assert report["energy_kj"]["mean"] > 0
    # a checkpoint of another algorithm, and a file that is not a checkpoint, are clean errors
    wrong = CliRunner().invoke(dvc_eval, ["--algo", "ca2c", "--checkpoint", str(checkpoint), "--scene", "tiny",
                                          "--episodes", "1", "--no-progress"])
    assert wrong.exit_code != 0 and "trained with 'impala'" in wrong.output
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    bad = CliRunner().invoke(dvc_eval, ["--algo", "impala", "--checkpoint", str(junk), "--scene", "tiny",
                                        "--episodes", "1", "--no-progress"])
    assert bad.exit_code != 0 and "cannot be read" in bad.output and "Traceback" not in bad.output
