"""Small things a newcomer meets first: --version and -h everywhere, dvc-scene generate keeping an
existing file, and an install without setuptools warnings."""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from disastervc.services.actor.cli import main as dvc_actor
from disastervc.services.coordinator.cli import main as dvc_cluster
from disastervc.services.evaluator.cli import main as dvc_eval
from disastervc.services.experiment.cli import main as dvc_experiment
from disastervc.services.learner.cli import main as dvc_learner
from disastervc.services.replay.cli import main as dvc_replay
from disastervc.services.scene_tool.cli import main as dvc_scene
from disastervc.services.trainer.cli import main as dvc_train

COMMANDS = {"dvc-actor": dvc_actor, "dvc-cluster": dvc_cluster, "dvc-eval": dvc_eval,
            "dvc-experiment": dvc_experiment, "dvc-learner": dvc_learner, "dvc-replay": dvc_replay,
            "dvc-scene": dvc_scene, "dvc-train": dvc_train}
ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_has_version_and_h(name: str):
    version = importlib.metadata.version("disastervc")
    result = CliRunner().invoke(COMMANDS[name], ["--version"], prog_name=name)
    assert result.exit_code == 0 and result.output == f"{name} (disastervc) {version}\n"
    short = CliRunner().invoke(COMMANDS[name], ["-h"], prog_name=name)
    assert short.exit_code == 0 and short.output.startswith(f"Usage: {name}")


def test_scene_generate_keeps_an_existing_file_unless_told(tmp_path: Path):
    out = tmp_path / "scene.json"
    out.write_text("mine")
    refused = CliRunner().invoke(dvc_scene, ["generate", "--pois", "175", "--out", str(out)])
    assert refused.exit_code == 2 and "exists: pass --overwrite" in refused.output
    assert out.read_text() == "mine"
    replaced = CliRunner().invoke(dvc_scene, ["generate", "--pois", "175", "--out", str(out), "--overwrite"])
    assert replaced.exit_code == 0, replaced.output
    assert out.read_text() != "mine"


def test_building_the_package_gives_no_setuptools_warnings(tmp_path: Path):
    result = subprocess.run([sys.executable, "setup.py", "build", "--build-base", str(tmp_path)], cwd=ROOT,
                            capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]
    output = result.stdout + result.stderr
    assert "Deprecat" not in output and "would be ignored" not in output, output[-3000:]
    built = tmp_path / "lib" / "disastervc" / "common"
    assert (built / "sim" / "scenes" / "tiny.json").is_file()
    assert (built / "experiments" / "data" / "reference_results.json").is_file()


def test_an_actor_whose_episode_log_cannot_be_opened_says_which_file(tmp_path: Path):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the log's folder should be")
    wanted = blocker / "actor0.jsonl"
    result = subprocess.run([sys.executable, "-m", "disastervc.services.actor", "--scene", "tiny", "--metrics-port",
                             "0", "--episode-log", str(wanted)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 1, result.stderr[-2000:]
    assert f"cannot open the episode log {wanted}" in result.stderr
    assert "Traceback" not in result.stderr
