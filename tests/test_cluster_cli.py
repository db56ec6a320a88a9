"""``dvc-cluster up`` as a person uses it: one run per run directory, and Ctrl-C that loses nothing."""

from __future__ import annotations

import dataclasses
import json
import re
import shlex
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner
from polling import wait_for
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from disastervc.common.algos.learner import LearnerStats
from disastervc.common.evaluation.evaluate import MEAN_NAMES as EVAL_METRICS
from disastervc.common.sim.core import EPISODE_METRIC_NAMES as METRIC_NAMES
from disastervc.common.training.summary import SUMMARY_KEYS
from disastervc.services.coordinator.cli import main

ROOT = Path(__file__).resolve().parent.parent


def test_a_non_empty_run_dir_is_refused_before_anything_starts(tmp_path: Path):
    (tmp_path / "summary.json").write_text("{}")
    result = CliRunner().invoke(main, ["up", "--scene", "tiny", "--run-dir", str(tmp_path), "--quiet"])
    assert result.exit_code == 2, result.output
    assert "is not empty (summary.json)" in result.output and "--overwrite" in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]  # no logs/, no config.json


def test_set_and_param_reach_the_run_and_a_bad_one_is_a_usage_error(tmp_path: Path):
    bad = CliRunner().invoke(main, ["up", "--scene", "tiny", "--run-dir", str(tmp_path / "a"), "--set", "lr=abc"])
    assert bad.exit_code == 2 and "lr" in bad.output, bad.output
    unknown = CliRunner().invoke(main, ["up", "--scene", "tiny", "--run-dir", str(tmp_path / "b"),
                                        "--param", "snr=3"])
    assert unknown.exit_code == 2 and "snr" in unknown.output, unknown.output
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def _updates(run_dir: Path) -> int:
    timeline = run_dir / "timeline.jsonl"
    lines = timeline.read_text().splitlines() if timeline.is_file() else []
    return json.loads(lines[-1])["updates"] if lines else 0


@pytest.mark.slow
def test_ctrl_c_stops_every_process_evaluates_and_says_so(tmp_path: Path):
    run_dir = tmp_path / "run"
    process = subprocess.Popen(
        [sys.executable, "-m", "disastervc.services.coordinator", "up", "--scene", "tiny", "--actors", "1",
         "--total-env-steps", "100000000", "--run-dir", str(run_dir), "--eval-episodes", "1", "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: _updates(run_dir) > 0 or process.poll() is not None, 180, "the learner's first update")
        process.send_signal(signal.SIGINT)
        stdout, stderr = process.communicate(timeout=120)
    finally:
        process.kill()
    assert process.returncode == 130, stderr[-3000:]
    assert "SIGINT: stopping the actors, the learner and the replay" in stderr
    assert "stopped by SIGINT" in stderr and "evaluation: " in stdout
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["stopped_by"] == "SIGINT" and summary["updates"] > 0 and "zeta" in summary
    assert all(entry["exit_codes"] == [0] for entry in summary["processes"].values())


@pytest.mark.slow
def test_the_makefile_run_recipe_works_twice_in_a_row(tmp_path: Path):
    recipe = re.search(r"^run: install\n\t(.*)$", (ROOT / "Makefile").read_text(), flags=re.M).group(1)
    words = shlex.split(recipe.replace("$(BIN)/dvc-cluster", "dvc-cluster").replace("$(MAIN_STEPS)", "2400")
                        .replace("city-earthquake", "tiny").replace("runs/main", str(tmp_path / "main")))
    assert words[:2] == ["dvc-cluster", "up"]
    command = [sys.executable, "-m", "disastervc.services.coordinator", *words[1:], "--eval-episodes", "1",
               "--quiet", "--set", "entropy_weight=0.02", "--param", "T=40"]
    event_files = []
    for _ in range(2):
        result = subprocess.run(command, capture_output=True, text=True, timeout=240)
        assert result.returncode == 0, result.stderr[-3000:]
        event_files.append(len(list((tmp_path / "main" / "tb").iterdir())))
    summary = json.loads((tmp_path / "main" / "summary.json").read_text())
    assert summary["stopped_by"] == "budget" and summary["env_steps"] >= 2400
    settings = json.loads((tmp_path / "main" / "config.json").read_text())
    assert settings["algo"]["entropy_weight"] == 0.02 and settings["sim"]["T"] == 40
    assert set(SUMMARY_KEYS) <= set(summary)  # the schema dvc-train writes too
    # the counters are those the processes ended with, the per-process ones and the totals alike
    processes = summary["processes"]
    assert processes["learner"]["updates"] == summary["updates"] > 0
    assert sum(processes[name]["env_steps"] for name in ("actor0", "actor1")) == summary["env_steps"]
    assert not list((tmp_path / "main" / "metrics").glob("*.final.prom"))
    assert summary["evaluation"]["episodes"] == 1 and summary["evaluation"]["zeta"] == summary["zeta"]
    assert event_files[0] == event_files[1] > 0  # the first run's events went with it
    # TensorBoard as from dvc-train, under its tags: the episodes, the learner's statistics and the
    # evaluation, every point at an env-step count the run went through (a scrape's, or the last)
    accumulator = EventAccumulator(str(tmp_path / "main" / "tb"), size_guidance={"scalars": 0})
    accumulator.Reload()
    tags = set(accumulator.Tags()["scalars"])
    expected = ({f"episode/{name}" for name in METRIC_NAMES} | {f"eval/{name}" for name in EVAL_METRICS}
                | {f"eval_greedy/{name}" for name in EVAL_METRICS}
                | {f"learner/{field.name}" for field in dataclasses.fields(LearnerStats)})
    assert expected <= tags, expected - tags
    assert {tag.split("/")[0] for tag in tags} == {"episode", "eval", "eval_greedy", "learner"}, tags
    assert summary["evaluation_greedy"]["greedy"] is True and summary["evaluation_greedy"]["episodes"] == 1
    timeline = [json.loads(line) for line in (tmp_path / "main" / "timeline.jsonl").read_text().splitlines()]
    env_step_axis = {line["env_steps"] for line in timeline} | {summary["env_steps"]}
    for tag in tags:
        assert {event.step for event in accumulator.Scalars(tag)} <= env_step_axis, tag
    assert max(e.step for e in accumulator.Scalars("learner/total_loss")) > summary["updates"]  # not updates
    assert [e.step for e in accumulator.Scalars("eval/zeta")] == [summary["env_steps"]]
    assert accumulator.Scalars("eval/zeta")[0].value == pytest.approx(summary["zeta"])


def test_a_resumed_run_counts_its_earlier_env_steps_toward_the_budget(tmp_path: Path):
    run_dir = tmp_path / "run"
    command = [sys.executable, "-m", "disastervc.services.coordinator", "up", "--scene", "tiny", "--algo", "impala",
               "--run-dir", str(run_dir), "--eval-episodes", "0", "--quiet", "--param", "T=40"]
    first = subprocess.run([*command, "--total-env-steps", "6000"], capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr[-3000:]
    before = json.loads((run_dir / "summary.json").read_text())
    lines_before = (run_dir / "timeline.jsonl").read_text().splitlines()
    budget = before["env_steps"] + 1000  # from what the first start made (the actors run on until stopped)
    second = subprocess.run([*command, "--total-env-steps", str(budget), "--resume"], capture_output=True, text=True,
                            timeout=300)
    assert second.returncode == 0, second.stderr[-3000:]
    after = json.loads((run_dir / "summary.json").read_text())
    assert after["earlier_starts"]["env_steps"] == before["env_steps"] >= 6000
    assert after["env_steps"] >= budget
    # the second start made the rest of the budget and its stop's overshoot, not the whole budget again
    assert after["env_steps"] - before["env_steps"] < before["env_steps"]
    assert after["episodes"] >= before["episodes"] and after["wall_s"] > before["wall_s"]
    # the timeline keeps the first start's lines and goes on from them
    timeline = (run_dir / "timeline.jsonl").read_text().splitlines()
    assert timeline[:len(lines_before)] == lines_before and len(timeline) > len(lines_before)
    steps = [json.loads(line)["env_steps"] for line in timeline]
    assert steps == sorted(steps) and steps[-1] >= budget


def test_earlier_progress_reads_the_furthest_record_and_survives_a_cut_file(tmp_path: Path):
    from disastervc.services.coordinator.cluster import TIMELINE_FILE, EarlierProgress

    assert EarlierProgress.of(tmp_path) == EarlierProgress()
    (tmp_path / "summary.json").write_text(json.dumps({"env_steps": 900, "episodes": 9, "wall_s": 30.0}))
    (tmp_path / TIMELINE_FILE).write_text('{"env_steps": 800, "episodes": 8, "wall_s": 29.0}\n'
                                          '{"env_steps": 1500, "episodes": 15, "wall_s": 50.5}\n')
    assert EarlierProgress.of(tmp_path) == EarlierProgress(1500, 15, 50.5)  # a start crashed after the summary
    (tmp_path / TIMELINE_FILE).write_text('{"env_steps": 800}\n{"env_ste')  # cut short by a kill
    assert EarlierProgress.of(tmp_path) == EarlierProgress(900, 9, 30.0)
