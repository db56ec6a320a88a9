"""`dvc-eval` on a real checkpoint written by the trainer, and the errors a user can make with one."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading

import pytest
from click.testing import CliRunner
from polling import wait_for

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
    assert bad.exit_code != 0 and "not a checkpoint file" in bad.output and "Traceback" not in bad.output


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("tiny") / "run"
    SerialTrainer(TrainConfig(algo="impala", scene="tiny", total_env_steps=300, run_dir=str(run_dir),
                              eval_episodes=0), show_progress=False).run()
    return run_dir / "checkpoints" / "latest.pth"


@pytest.mark.parametrize("args", [["--scene", "city-earthquake"], ["--scene", "tiny", "--param", "n_polar=3"]])
def test_a_checkpoint_for_other_observations_or_actions_is_a_one_line_error(tiny_checkpoint, args):
    result = CliRunner().invoke(dvc_eval, ["--algo", "impala", "--checkpoint", str(tiny_checkpoint), *args,
                                           "--episodes", "1", "--no-progress"])
    assert result.exit_code == 2, result.output
    assert "scene 'tiny'" in result.output and "trained on observations" in result.output
    assert "evaluate it on the scene and --param it was trained with" in result.output
    assert "Traceback" not in result.output


def test_a_text_file_as_checkpoint_says_what_to_pass(tmp_path):
    text = tmp_path / "notes.pth"
    text.write_text("hello")
    result = CliRunner().invoke(dvc_eval, ["--algo", "impala", "--checkpoint", str(text), "--scene", "tiny"])
    assert result.exit_code == 2 and "KeyError" not in result.output
    assert "not a checkpoint file" in result.output and "checkpoints/latest.pth" in result.output


@pytest.mark.parametrize("number", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_keeps_the_finished_episodes(tmp_path, number):
    out = tmp_path / "partial.json"
    seen: list[str] = []
    with subprocess.Popen([sys.executable, "-m", "disastervc.services.evaluator.cli", "--algo", "random",
                           "--scene", "tiny", "--episodes", "100000", "--json", str(out)],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as process:
        reader = threading.Thread(target=lambda: seen.extend(iter(lambda: process.stderr.read(1), "")), daemon=True)
        reader.start()
        try:
            # the progress bar counts finished episodes: wait for the first
            wait_for(lambda: re.search(r"\b[1-9]\d*/100000", "".join(seen)) or process.poll() is not None, 120,
                     "the first finished episode")
            process.send_signal(number)
            stdout = process.stdout.read()
            process.wait(timeout=60)
            reader.join(timeout=10)
        finally:
            process.kill()
    stderr = "".join(seen)
    assert process.returncode == 130, stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["interrupted"] is True and report["episodes"] == len(report["per_episode"]) >= 1
    assert f"interrupted: the {report['episodes']} of 100000 episodes that finished" in stderr
    assert "| zeta" in stdout and "Traceback" not in stderr


class _OneAtATime:
    """A learned policy seen through the single-episode protocol only (not a BatchPolicy)."""

    def __init__(self, inner):
        self.inner = inner

    def reset(self, scene, params, seed):
        self.inner.reset(scene, params, seed)

    def act(self, obs, env):
        return self.inner.act(obs, env)


@pytest.mark.parametrize("greedy", [False, True])
def test_side_by_side_episodes_score_exactly_as_one_at_a_time(tiny_checkpoint, greedy):
    from disastervc.common.evaluation.evaluate import BATCH_EPISODES, BatchPolicy, evaluate
    from disastervc.common.training.learned_policies import load_learned_policy

    policy = load_learned_policy("impala", tiny_checkpoint, greedy=greedy)
    assert isinstance(policy, BatchPolicy)
    episodes = BATCH_EPISODES + 3  # two groups
    batched = evaluate(lambda: policy, "tiny", episodes=episodes, seed=5, progress=False)
    single = evaluate(lambda: _OneAtATime(policy), "tiny", episodes=episodes, seed=5, progress=False)
    assert [e.seed for e in batched.episodes] == list(range(5, 5 + episodes))
    assert [e.to_json_dict() for e in batched.episodes] == [e.to_json_dict() for e in single.episodes]
    if not greedy:  # the seeds matter: not every episode is the same
        assert len({e.episode_return for e in batched.episodes}) > 1
