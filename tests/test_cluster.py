"""The distributed service for real: separate OS processes, ZeroMQ over loopback TCP, Prometheus
endpoints, checkpoints and TensorBoard files, on the tiny scene."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from polling import wait_for
from prometheus_client.parser import text_string_to_metric_families

from disastervc.common.evaluation.report import format_number
from disastervc.common.training.checkpoint import latest_checkpoint, load_checkpoint
from disastervc.common.training.summary import TRANSPORT_KEYS
from disastervc.services.actor.service import read_episode_log
from disastervc.services.coordinator.cluster import ephemeral_port_floor, free_port
from disastervc.services.coordinator.scrape import parse_samples, scrape_text, total

pytestmark = pytest.mark.slow
PYTHON = sys.executable
EXPECTED = {
    "actor": {"dvc_env_steps_total", "dvc_episodes_total", "dvc_trajectory_batches_sent_total",
              "dvc_actor_weight_version", "dvc_weight_broadcast_latency_seconds_count", "dvc_episode_xi"},
    "learner": {"dvc_learner_updates_total", "dvc_learner_transitions_total", "dvc_learner_loss",
                "dvc_learner_weight_version", "dvc_learner_policy_lag_versions_count",
                "dvc_weights_published_total"},
    "replay": {"dvc_trajectory_batches_received_total", "dvc_replay_batches_served_total",
               "dvc_replay_occupancy_batches", "dvc_replay_uses_per_batch_count"},
}


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_free_ports_lie_below_the_ephemeral_range_and_are_never_handed_out_twice():
    # a port the kernel may draw as a connection's local port can be taken by a socket dialling it
    ports = [free_port() for _ in range(40)]
    assert len(set(ports)) == len(ports)
    assert all(1024 <= port < ephemeral_port_floor() for port in ports)
    for port in ports[:5]:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
            probe.bind(("127.0.0.1", port))  # really free


def test_cluster_up_trains_with_two_actors_and_leaves_nothing_behind(tmp_path):
    run_dir = tmp_path / "run"
    config = tmp_path / "cluster.toml"
    # small actor batches, so that the learner keeps up with two actors on two cores
    config.write_text("[train]\nenvs_per_actor = 2\n")
    result = subprocess.run(
        [PYTHON, "-m", "disastervc.services.coordinator", "up", "--config", str(config), "--scene", "tiny",
         "--actors", "2", "--total-env-steps", "3600", "--run-dir", str(run_dir), "--eval-episodes", "2",
         "--quiet"],
        capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]
    assert f"run directory: {run_dir}" in result.stdout
    summary = json.loads((run_dir / "summary.json").read_text())
    evaluation = next(line for line in result.stdout.splitlines() if line.startswith("evaluation: "))
    assert f"xi {format_number(summary['xi'], 3)}," in evaluation  # a small xi shows its digits, not 0.000
    assert summary["env_steps"] >= 3600 and summary["episodes"] >= 3600 // 60 - 4  # 4 envs, T = 60
    assert summary["updates"] > 0 and summary["weight_version"] > 1
    for key in ("zeta", "sigma", "kappa"):
        assert 0.0 <= summary[key] <= 1.0
    assert summary["xi"] >= 0.0 and summary["energy_kj"] > 0.0
    processes = summary["processes"]
    # trajectories from both actors reached the learner
    assert set(processes["learner"]["batches_by_actor"]) == {"0", "1"}
    assert all(v > 0 for v in processes["learner"]["batches_by_actor"].values())
    # every actor holds weights newer than the initial ones (version 1)
    assert processes["actor0"]["weight_version"] > 1 and processes["actor1"]["weight_version"] > 1
    # the replay reused batches, never more than b_K = 3 times
    replay = parse_samples((run_dir / "metrics" / "replay.prom").read_text())
    uses = {labels["le"]: value for labels, value in replay["dvc_replay_uses_per_batch_bucket"]}
    assert uses["1.0"] < uses["3.0"] == total(replay, "dvc_replay_uses_per_batch_count")
    # and sent the later uses as batch ids (the learner held those batches), none of which it missed
    assert 0 < total(replay, "dvc_replay_batches_repeated_total") <= uses["3.0"] - uses["1.0"]
    learner = parse_samples((run_dir / "metrics" / "learner.prom").read_text())
    assert total(learner, "dvc_messages_rejected_total") == 0
    # every /metrics text parses and holds the expected names
    for name in ("actor0", "actor1", "learner", "replay"):
        text = (run_dir / "metrics" / f"{name}.prom").read_text()
        names = {s.name for family in text_string_to_metric_families(text) for s in family.samples}
        assert EXPECTED[name.rstrip("01")] <= names, name
    targets = json.loads((run_dir / "prometheus_targets.json").read_text())
    assert {t["labels"]["process"] for t in targets} == {"actor0", "actor1", "learner", "replay", "coordinator"}
    # checkpoint, TensorBoard, config
    checkpoint = load_checkpoint(latest_checkpoint(run_dir / "checkpoints"))
    assert checkpoint["learner"]["counters"]["updates"] == summary["updates"]
    assert list((run_dir / "tb").glob("events.out.tfevents.*"))
    assert json.loads((run_dir / "config.json").read_text())["train"]["scene"] == "tiny"
    # the timeline: counters never go back, and both actors' finished episodes were reported
    timeline = [json.loads(line) for line in (run_dir / "timeline.jsonl").read_text().splitlines()]
    steps = [line["env_steps"] for line in timeline]
    assert steps == sorted(steps) and steps[-1] >= 3600
    assert timeline[-1]["transitions"] > 0
    reported = {name for line in timeline for name in line["episode_reports"]}
    assert reported == {"actor0", "actor1"}
    assert all(0.0 <= r["zeta"] <= 1.0 and r["xi"] >= 0.0
               for line in timeline for r in line["episode_reports"].values())
    # each actor's episode log holds every episode it finished (the metrics keep only the newest), in order
    logged = {name: read_episode_log(run_dir / "episodes" / f"{name}.jsonl") for name in ("actor0", "actor1")}
    assert sum(len(lines) for lines in logged.values()) == summary["episodes"]
    for index, lines in enumerate(logged.values()):
        assert lines and all(line["actor"] == index and 0.0 <= line["zeta"] <= 1.0 for line in lines)
        assert [line["time"] for line in lines] == sorted(line["time"] for line in lines)
        assert 0 < lines[-1]["actor_env_steps"] <= processes[f"actor{index}"]["env_steps"]
    # every batch an actor sent is accounted for, with the counters the processes ended with: taken into
    # the RER, refused, or in flight at the stop (the replay read it while the actors stopped); none lost
    assert set(TRANSPORT_KEYS) <= set(summary)
    assert summary["trajectory_batches_sent"] == sum(processes[a]["batches_sent"] for a in ("actor0", "actor1"))
    assert summary["trajectory_batches_sent"] == (summary["trajectory_batches_received"]
                                                  + summary["trajectory_batches_rejected"]
                                                  + summary["batches_in_flight_at_stop"] + summary["batches_lost"])
    assert summary["batches_lost"] == 0, summary
    assert processes["replay"]["batches_in_flight_at_stop"] == summary["batches_in_flight_at_stop"]
    assert all(entry["counters"] == "final" for entry in processes.values())
    # no process left running, and all stopped cleanly
    for name, entry in processes.items():
        assert entry["exit_codes"] == [0], name
        assert not any(alive(pid) for pid in entry["pids"]), name


def metric(port: int, name: str, **labels: str) -> float:
    text = scrape_text("127.0.0.1", port)
    return total(parse_samples(text), name, **labels) if text else -1.0


class HandStarted:
    """Services started one by one by their own commands, as a person would in three terminals."""

    def __init__(self, tmp_path: Path) -> None:
        self.run_dir = tmp_path / "run"
        self.config = tmp_path / "cluster.toml"
        self.endpoints = {name: f"tcp://127.0.0.1:{free_port()}" for name in ("trajectories", "batches", "weights")}
        self.config.write_text(
            '[train]\nscene = "tiny"\nalgo = "impact"\ncheckpoint_every_updates = 5\n'
            f'run_dir = "{self.run_dir}"\n[algo]\nt_sync = 1\n'
            '[cluster]\nrepublish_interval_s = 0.5\nweights_wait_s = 60.0\n')
        self.processes: dict[str, subprocess.Popen] = {}
        self.ports: dict[str, int] = {}
        self.stderr_files: list = []

    def _stderr(self, name: str):  # noqa: ANN202 - a file object
        """Where a process's stderr goes (crashes of native code show only there)."""
        handle = open(self.run_dir.parent / f"{name}.stderr", "ab")  # noqa: SIM115 - closed in close_files
        self.stderr_files.append(handle)
        return handle

    def close_files(self) -> None:
        for handle in self.stderr_files:
            handle.close()

    def start(self, name: str, module: str, *extra: str) -> None:
        self.ports[name] = free_port()
        flags = [f"--{k}={v}" for k, v in self.endpoints.items()]
        self.processes[name] = subprocess.Popen(
            [PYTHON, "-m", f"disastervc.services.{module}", "--config", str(self.config), *flags,
             "--metrics-port", str(self.ports[name]), "--log-file", str(self.run_dir.parent / f"{name}.log"), *extra],
            stdout=subprocess.DEVNULL, stderr=self._stderr(name))

    def stop(self, name: str) -> int:
        process = self.processes.pop(name)
        process.send_signal(signal.SIGTERM)
        return process.wait(timeout=30)

    def stop_all(self) -> None:
        for name in list(self.processes):
            process = self.processes.pop(name)
            process.kill()
            process.wait(timeout=10)


def test_services_by_hand_late_actor_and_learner_resume(tmp_path):
    cluster = HandStarted(tmp_path)
    try:
        cluster.start("replay", "replay")
        cluster.start("learner", "learner")
        cluster.start("actor0", "actor", "--actor-id", "0", "--envs", "2")
        wait_for(lambda: metric(cluster.ports["learner"], "dvc_learner_updates_total") >= 6, 120, "learner updates")
        version = metric(cluster.ports["learner"], "dvc_learner_weight_version")
        # an actor that starts after the last publish still gets the current weights
        cluster.start("actor1", "actor", "--actor-id", "1", "--envs", "2")
        wait_for(lambda: metric(cluster.ports["actor1"], "dvc_actor_weight_version") >= version, 90,
                 "late actor weights")
        assert metric(cluster.ports["actor1"], "dvc_trajectory_batches_sent_total") >= 0
        # a learner restarted with --resume continues its update count and weight version
        before = metric(cluster.ports["learner"], "dvc_learner_updates_total")
        assert cluster.stop("learner") == 0
        saved = load_checkpoint(latest_checkpoint(cluster.run_dir / "checkpoints"))["learner"]["counters"]
        assert saved["updates"] >= before
        cluster.start("learner", "learner", "--resume")
        wait_for(lambda: metric(cluster.ports["learner"], "dvc_learner_updates_total") > saved["updates"], 120,
                 "resumed learner updates")
        assert metric(cluster.ports["learner"], "dvc_learner_weight_version") > saved["weight_version"]
        for name in ("actor0", "actor1", "learner", "replay"):
            assert cluster.stop(name) == 0, name
    finally:
        cluster.stop_all()
        cluster.close_files()
    assert torch.load(latest_checkpoint(cluster.run_dir / "checkpoints"), weights_only=True)["format"]


@pytest.mark.parametrize("algo", ["impala", "impact", "ca2c"])
def test_every_algorithm_runs_through_the_cluster(tmp_path, algo):
    run_dir = tmp_path / algo
    result = subprocess.run(
        [PYTHON, "-m", "disastervc.services.coordinator", "up", "--algo", algo, "--scene", "tiny",
         "--total-env-steps", "1200", "--run-dir", str(run_dir), "--eval-episodes", "1", "--quiet"],
        capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["updates"] > 0 and summary["env_steps"] >= 1200
    checkpoint = load_checkpoint(latest_checkpoint(run_dir / "checkpoints"))
    assert checkpoint["learner"]["config_name"] == algo
    # ca2c is synchronous: the learner steps its own envs, with no actors and no replay
    assert (set(summary["processes"]) == {"learner"}) == (algo == "ca2c")
