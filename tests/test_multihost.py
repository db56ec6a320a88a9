"""Multi-host runs: the [[cluster.hosts]] config, process planning and SSH commands, the remote
stdin watchdog, and a real run across two hosts, Linux network namespaces dvcA (10.77.0.1: replay
and learner) and dvcB (10.77.0.2: two actors), each with its own sshd (tests/netns/setup_hosts.sh)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from polling import wait_for

from disastervc.common.cluster.config import ClusterConfig
from disastervc.common.cluster.hosts import HostConfig, host_endpoints, process_cluster
from disastervc.common.config.loader import ConfigError, load_config_file
from disastervc.common.training.config import TrainConfig
from disastervc.common.wire.security import generate_keys
from disastervc.services.coordinator.cluster import ClusterRun, loopback_endpoints
from disastervc.services.coordinator.launch import (
    REMOTE_WRAPPER,
    final_metrics_from_log,
    host_check_command,
    remote_command,
)
from disastervc.services.coordinator.scrape import parse_samples, scrape_text, total
from disastervc.services.coordinator.supervisor import ProcessSpec, Supervisor

PYTHON = sys.executable
NETNS_DIR = Path(__file__).parent / "netns"
HOST_A, HOST_B = "10.77.0.1", "10.77.0.2"
STUBBORN = "import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\nprint('up', flush=True)\ntime.sleep(60)"
POLITE = ("import signal, sys, time\nsignal.signal(signal.SIGTERM, lambda *_: (print('got TERM', flush=True), "
          "sys.exit(0)))\nprint('up', flush=True)\ntime.sleep(60)")


@pytest.fixture(scope="module")
def keys_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("curve") / "keys"
    generate_keys(folder)
    return folder


def hosts_toml(keys: Path, ssh_options: list[str], extra: str = "") -> str:
    options = json.dumps(ssh_options)
    return (f'[train]\nenvs_per_actor = 2\n[cluster]\nkeys_dir = "{keys}"\nmetrics_bind = "0.0.0.0"\n{extra}'
            f'[[cluster.hosts]]\naddress = "{HOST_A}"\nssh_user = "root"\nservices = ["replay", "learner"]\n'
            f'ssh_options = {options}\n'
            f'[[cluster.hosts]]\naddress = "{HOST_B}"\nssh_user = "root"\nactors = 2\nssh_options = {options}\n')


# -- config -------------------------------------------------------------------------------------------
def test_hosts_table_from_toml(tmp_path, keys_dir):
    path = tmp_path / "cluster.toml"
    path.write_text(hosts_toml(keys_dir, ["-i", "key"], extra="base_port = 7000\n"))
    cluster = ClusterConfig.from_dict(load_config_file(path)["cluster"])
    assert cluster.hosts[0] == HostConfig(HOST_A, "root", ("replay", "learner"), 0, ("-i", "key"))
    assert cluster.hosts[1].actors == 2 and cluster.hosts[1].remote
    assert host_endpoints(cluster) == {"trajectories": f"tcp://{HOST_A}:7000", "batches": f"tcp://{HOST_A}:7001",
                                       "weights": f"tcp://{HOST_A}:7002"}
    actor_side = process_cluster(cluster, cluster.hosts[1])
    assert actor_side.hosts == () and actor_side.metrics_host == "0.0.0.0"
    assert actor_side.trajectories == f"tcp://{HOST_A}:7000"
    assert loopback_endpoints(cluster) is cluster  # a multi-host run keeps its planned ports


@pytest.mark.parametrize(("hosts", "extra", "message"), [
    ([{"address": "h1", "services": ["replay"]}, {"address": "h2", "actors": 1}], {},
     "exactly one host must run the learner"),
    ([{"address": "h1", "services": ["replay", "learner"]}, {"address": "h2", "services": ["learner"]}], {},
     "exactly one host must run the learner (services = [\"learner\", ...]); found 2: h1, h2"),
    ([{"address": "h1", "services": ["replay", "learner"]}, {"address": "h1", "actors": 2}], {},
     "each host needs its own address; h1 is listed more than once"),
    ([{"address": "h1", "services": ["replay", "learner"], "actors": -1}], {}, "actors must be an integer >= 0"),
    ([{"address": "h1", "services": ["replay", "learner", "coffee"]}], {}, "services must list each of"),
    ([{"address": "h1", "services": ["replay", "learner"]}, {"address": "h2", "ssh_user": "root", "actors": 1}],
     {}, "neither cluster.hosts[1].metrics_bind nor cluster.metrics_bind is set"),
    ([{"address": "h1", "services": ["replay", "learner"]},
      {"address": "h2", "ssh_user": "root", "actors": 1, "metrics_bind": "127.0.0.1"}], {}, "is loopback"),
    ([{"address": "h1", "services": ["replay", "learner"]}, {"address": "h2", "actors": 1}], {"keys_dir": None},
     "CURVE encryption is required"),
    ([{"address": "h1", "services": ["replay", "learner"]}], {"base_port": 70000}, "cluster.base_port"),
    ([{"address": "h1", "services": ["replay", "learner"], "python": "python3"}], {}, "python must be an absolute"),
    ([{"address": "h1", "services": ["replay", "learner"]},
      {"address": "h2", "ssh_user": "-oProxyCommand=touch /tmp/x", "actors": 1, "metrics_bind": "0.0.0.0"}], {},
     "ssh_user must be a plain user name"),
])
def test_hosts_validation_names_the_field(keys_dir, hosts, extra, message):
    values = {"hosts": hosts, "keys_dir": str(keys_dir), **extra}
    with pytest.raises(ConfigError) as error:
        ClusterConfig.from_dict(values, where="cluster.toml: cluster")
    assert message in str(error.value)


# -- planning and commands ----------------------------------------------------------------------------
def test_plan_places_processes_on_their_hosts(tmp_path, keys_dir):
    cluster = ClusterConfig(keys_dir=str(keys_dir), metrics_bind="0.0.0.0", base_port=6000, hosts=(
        HostConfig("10.9.0.1", None, ("replay", "learner"), 1, workdir=str(tmp_path)),
        HostConfig("10.9.0.2", "dvc", actors=2, ssh_options=("-p", "2222"), python="/opt/py/bin/python"),
        HostConfig("10.9.0.3", "dvc", actors=1, metrics_bind="10.9.0.3")))
    run = ClusterRun(TrainConfig(run_dir=str(tmp_path / "run"), scene="tiny"), cluster, show_progress=False)
    specs = {spec.name: spec for spec in run.plan()}
    assert list(specs) == ["replay", "learner", "actor0", "actor1", "actor2", "actor3"]
    assert [s.metrics_port for s in specs.values()] == list(range(6003, 6009))
    assert run.train.actors == 4
    local = specs["replay"]
    assert local.remote is None and local.argv[:4] == (PYTHON, "-u", "-m", "disastervc.services.replay")
    assert local.host == "10.9.0.1" and local.cwd == str(tmp_path)
    remote = specs["actor2"]
    assert remote.remote == "dvc@10.9.0.2" and remote.host == "10.9.0.2"
    assert remote.argv[:8] == ("ssh", "-T", "-o", "BatchMode=yes", "-o", "ServerAliveInterval=5", "-o",
                               "ServerAliveCountMax=3")
    assert remote.argv[8:12] == ("-p", "2222", "--", "dvc@10.9.0.2")  # no destination read as an option
    assert "/opt/py/bin/python -u -m disastervc.services.actor" in remote.argv[-1]
    assert "--actor-id 2" in remote.argv[-1] and "--log-file" not in remote.argv[-1]
    assert specs["actor3"].host == "10.9.0.3"
    assert specs["learner"].restart_extra == ("--resume",)
    # each process's own config: the multi-host endpoints and its /metrics interface
    document = json.loads(run.process_configs[tmp_path / "run" / "process-config" / "actor3.json"])
    assert document["cluster"]["trajectories"] == "tcp://10.9.0.1:6000"
    assert document["cluster"]["metrics_host"] == "10.9.0.3" and document["cluster"]["hosts"] == []
    assert document["train"]["actors"] == 4


def test_remote_command_writes_the_config_and_passes_appended_flags(tmp_path):
    config = tmp_path / "run dir" / "process-config" / "actor0.json"
    text = json.dumps({"train": {"scene": "it's \"tiny\" $HOME `x`"}})
    reader = "import json, sys; print(json.load(open(sys.argv[1]))['train']['scene'], sys.argv[2:])"
    command = remote_command((PYTHON, "-c", reader, str(config)), config, text, str(tmp_path), grace_s=1.0)
    # what a remote login shell does with ssh's command line, plus a flag ssh appended on restart;
    # stdin stays open (an ssh session's does), since end of input would stop the process
    shell = subprocess.Popen(["sh", "-c", command + " --resume"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        assert shell.wait(timeout=30) == 0, shell.stderr.read()
        assert shell.stdout.read().strip() == "it's \"tiny\" $HOME `x` ['--resume']"
    finally:
        close(shell)
    assert json.loads(config.read_text()) == json.loads(text)


def test_a_remote_process_s_final_metrics_come_back_on_its_session(tmp_path):
    """The service writes its final metrics on its host's disk; the wrapper prints them after it ended
    (the coordinator reads the last block from the session's log) and keeps its exit status."""
    final = tmp_path / "run" / "metrics" / "actor0.final.prom"
    writer = ("import pathlib, sys; path = pathlib.Path(sys.argv[1]); path.parent.mkdir(parents=True); "
              "path.write_text('dvc_env_steps_total 42.0\\n'); print('ran'); sys.exit(4)")
    config = tmp_path / "run" / "process-config" / "actor0.json"
    command = remote_command((PYTHON, "-c", writer, str(final)), config, "{}", None, grace_s=1.0,
                             final_metrics=final)
    shell = subprocess.Popen(["sh", "-c", command], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        assert shell.wait(timeout=30) == 4, shell.stderr.read()
        earlier = "an earlier run's block\n# dvc-final-metrics begin\nold 1\n# dvc-final-metrics end\n"
        log = earlier + shell.stdout.read()
    finally:
        close(shell)
    assert log.splitlines()[4] == "ran"
    assert final_metrics_from_log(log) == "dvc_env_steps_total 42.0\n"
    assert not final.exists() and final_metrics_from_log("no block") is None


def close(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.kill()
    process.wait(timeout=10)
    for stream in (process.stdin, process.stdout, process.stderr):
        if stream is not None:
            stream.close()


def wrapped(code: str, grace_ticks: int = 10) -> subprocess.Popen:
    return subprocess.Popen(["bash", "-c", REMOTE_WRAPPER, "dvc-remote", str(grace_ticks), PYTHON, "-c", code],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)


def test_wrapper_turns_stdin_lines_and_end_of_input_into_signals():
    polite, orphaned, stubborn, exits_itself = started = [
        wrapped(POLITE), wrapped(POLITE), wrapped(STUBBORN, grace_ticks=5), wrapped("import sys; sys.exit(3)")]
    try:
        for process in (polite, orphaned, stubborn):
            assert process.stdout.readline().strip() == "up"
        polite.stdin.write("TERM\n")
        polite.stdin.flush()
        assert polite.wait(timeout=10) == 0 and polite.stdout.read().strip() == "got TERM"
        orphaned.stdin.close()  # what the remote side sees when the local ssh dies
        assert orphaned.wait(timeout=10) == 0 and orphaned.stdout.read().strip() == "got TERM"
        closed_at = time.monotonic()
        stubborn.stdin.close()
        assert stubborn.wait(timeout=10) == 128 + signal.SIGKILL
        assert 0.9 <= time.monotonic() - closed_at < 5.0  # SIGKILL only after the 5 x 0.2 s grace
        assert exits_itself.wait(timeout=10) == 3  # the service's status is the session's status
    finally:
        for process in started:
            close(process)


def test_supervisor_stops_a_remote_process_through_its_session(tmp_path):
    """The wrapper run locally stands in for ssh: stop() must ask through stdin, not signal."""
    specs = [ProcessSpec(name, "actor", ("bash", "-c", REMOTE_WRAPPER, "dvc-remote", "5", PYTHON, "-c", code),
                         tmp_path / f"{name}.stdout", 0, remote="nobody@nowhere")
             for name, code in (("polite", POLITE), ("stubborn", STUBBORN))]
    supervisor = Supervisor(specs, restart_budget=0, restart_backoff_s=1.0)
    supervisor.start_all()
    deadline = time.monotonic() + 30
    while not all("up" in (tmp_path / f"{n}.stdout").read_text() for n in ("polite", "stubborn")):
        assert time.monotonic() < deadline, "wrapped processes did not start"
        time.sleep(0.1)
    started = time.monotonic()
    supervisor.stop(("actor",), timeout_s=2.0)
    assert time.monotonic() - started < 8.0
    assert supervisor.processes["polite"].exit_codes == [0]
    assert "got TERM" in (tmp_path / "polite.stdout").read_text()
    assert supervisor.processes["stubborn"].exit_codes == [128 + signal.SIGKILL]


# -- two hosts in network namespaces -----------------------------------------------------------------
def netns_available() -> bool:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return False
    return subprocess.run(["ip", "netns", "list"], capture_output=True, timeout=10).returncode == 0


@pytest.fixture(scope="module")
def netns_hosts(tmp_path_factory):
    """dvcA and dvcB with their sshd; torn down afterwards, whatever happened."""
    if not netns_available():
        pytest.skip("the multi-host test needs root and ip netns (Linux network namespaces)")
    state = Path(os.environ.get("DVC_NETNS_DIR", "/tmp/dvc-netns"))
    teardown = ["bash", str(NETNS_DIR / "teardown_hosts.sh"), str(state)]
    try:
        subprocess.run(["bash", str(NETNS_DIR / "setup_hosts.sh"), str(state)], check=True, timeout=600,
                       stdin=subprocess.DEVNULL)
        yield ["-F", "none", "-i", str(state / "client_key"), "-o", f"UserKnownHostsFile={state / 'known_hosts'}",
               "-o", "StrictHostKeyChecking=yes"]
    finally:
        subprocess.run(teardown, timeout=60, stdin=subprocess.DEVNULL)


def namespace_processes(namespace: str) -> dict[int, str]:
    """pid -> command line of every process in ``namespace`` except its sshd."""
    pids = subprocess.run(["ip", "netns", "pids", namespace], capture_output=True, text=True, timeout=10).stdout
    found = {}
    for pid in map(int, pids.split()):
        try:
            comm = Path(f"/proc/{pid}/comm").read_text().strip()
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue  # gone meanwhile
        if comm != "sshd":
            found[pid] = cmdline
    return found


def scraped(address: str, port: int) -> dict:
    text = scrape_text(address, port)
    return parse_samples(text) if text else {}


@pytest.mark.slow
def test_killing_the_local_ssh_ends_the_remote_process(netns_hosts, tmp_path):
    config = tmp_path / "cfg.json"
    command = remote_command((PYTHON, "-c", POLITE + "  # dvc-watchdog-probe"), config, "{}", None, grace_s=2.0)
    ssh = subprocess.Popen(["ssh", "-T", "-o", "BatchMode=yes", *netns_hosts, f"root@{HOST_A}", command],
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert ssh.stdout.readline().strip() == b"up"
        remote = [pid for pid, cmd in namespace_processes("dvcA").items() if "dvc-watchdog-probe" in cmd]
        assert remote, "the probe does not run in dvcA"
        ssh.kill()
        ssh.wait(timeout=10)
        wait_for(lambda: not any("dvc-watchdog-probe" in c for c in namespace_processes("dvcA").values()), 10,
                 "the remote process to end after its ssh was killed")
    finally:
        close(ssh)


@pytest.mark.slow
def test_unreachable_host_fails_before_anything_starts(netns_hosts, tmp_path, keys_dir):
    config = tmp_path / "cluster.toml"
    without_key = [o for o in netns_hosts if o != "-i" and not o.endswith("client_key")]
    config.write_text(hosts_toml(keys_dir, without_key))
    result = subprocess.run([PYTHON, "-m", "disastervc.services.coordinator", "up", "--config", str(config),
                             "--scene", "tiny", "--run-dir", str(tmp_path / "run"), "--quiet"],
                            capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert result.returncode == 1
    assert f"host {HOST_A}: ssh root@{HOST_A} check failed" in result.stderr
    assert "Permission denied" in result.stderr
    assert not (tmp_path / "run" / "processes.json").exists()


@pytest.mark.slow
def test_two_hosts_train_restart_and_stop_on_sigterm(netns_hosts, tmp_path, keys_dir):
    run_dir = tmp_path / "run"
    config = tmp_path / "cluster.toml"
    config.write_text(hosts_toml(keys_dir, netns_hosts))
    coordinator = subprocess.Popen(
        [PYTHON, "-m", "disastervc.services.coordinator", "up", "--config", str(config), "--scene", "tiny",
         "--total-env-steps", "10000000", "--run-dir", str(run_dir), "--eval-episodes", "0", "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
    try:
        def all_started() -> dict | None:  # processes.json is rewritten as each process starts
            path = run_dir / "processes.json"
            processes = json.loads(path.read_text()) if path.exists() else {}
            return processes if processes and all(e["pid"] is not None for e in processes.values()) else None

        processes = wait_for(all_started, 60, "processes.json with every process started")
        ports = {name: entry["metrics_port"] for name, entry in processes.items()}
        assert {e["metrics_host"] for n, e in processes.items() if n.startswith("actor")} == {HOST_B}

        def learner_has_batches_from_both() -> bool:
            samples = scraped(HOST_A, ports["learner"])
            by_actor = {labels.get("actor"): v for labels, v in samples.get("dvc_learner_batches_received_total", [])}
            return total(samples, "dvc_learner_updates_total") > 0 and all(by_actor.get(a, 0) > 0 for a in "01")
        wait_for(learner_has_batches_from_both, 150, "learner updates on batches from both actors")
        # kill actor1's local ssh: its remote process must go, and the supervisor must restart it
        actor1_remote = {p for p, c in namespace_processes("dvcB").items() if "--actor-id 1" in c}
        assert actor1_remote
        os.kill(processes["actor1"]["pid"], signal.SIGKILL)
        wait_for(lambda: not actor1_remote & set(namespace_processes("dvcB")), 10, "the old actor1 to end")
        wait_for(lambda: json.loads((run_dir / "processes.json").read_text())["actor1"]["restarts"] == 1, 30,
                 "actor1's restart")
        wait_for(lambda: total(scraped(HOST_B, ports["actor1"]), "dvc_actor_weight_version") > 1, 90,
                 "the restarted actor1 to get trained weights")
        assert namespace_processes("dvcA") and namespace_processes("dvcB")
        time.sleep(2.5)  # the coordinator scrapes every second: its last scrape sees what we saw
        # SIGTERM to the coordinator ends every process on both hosts within 10 s
        signalled = time.monotonic()
        coordinator.send_signal(signal.SIGTERM)
        coordinator.wait(timeout=10)
        wait_for(lambda: not namespace_processes("dvcA") and not namespace_processes("dvcB"),
                 max(0.5, 10 - (time.monotonic() - signalled)), "both hosts to be empty")
        elapsed_s = time.monotonic() - signalled
        print(f"SIGTERM to empty hosts: {elapsed_s:.1f} s")
        assert elapsed_s <= 10.0
    finally:
        if coordinator.poll() is None:
            coordinator.kill()
        stdout, stderr = coordinator.communicate(timeout=30)
    assert coordinator.returncode == 130, stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    learner = summary["processes"]["learner"]
    assert summary["updates"] > 0 and learner["updates"] > 0
    assert set(learner["batches_by_actor"]) == {"0", "1"} and min(learner["batches_by_actor"].values()) > 0
    for name in ("actor0", "actor1"):
        assert summary["processes"][name]["weight_version"] > 1, name
        assert summary["processes"][name]["host"] == f"root@{HOST_B}"
    assert summary["restarts"] == {"replay": 0, "learner": 0, "actor0": 0, "actor1": 1}
    assert summary["processes"]["actor1"]["exit_codes"] == [-signal.SIGKILL, 0]  # its ssh was killed
    for name in ("replay", "learner", "actor0"):
        assert summary["processes"][name]["exit_codes"] == [0], name
    # logs of the remote processes came back through ssh; the learner checkpointed on its host
    assert "trajectories to tcp://10.77.0.1:5555" in (run_dir / "logs" / "actor0.stdout").read_text()
    assert "checkpoint" in (run_dir / "logs" / "learner.stdout").read_text()
    targets = {t["labels"]["process"]: t["targets"][0] for t in
               json.loads((run_dir / "prometheus_targets.json").read_text())}
    assert targets["learner"] == f"{HOST_A}:{ports['learner']}" and targets["actor1"] == f"{HOST_B}:{ports['actor1']}"


def test_the_host_check_quotes_every_configured_path(keys_dir, tmp_path):
    """A python path or keys folder with quotes and a command substitution reaches the remote shell as
    text: the check fails naming it, and nothing it spells is run."""
    pwned = tmp_path / "pwned"
    odd = tmp_path / f"it's $(touch {pwned})"  # the keys folder here, absent "there" (removed below)
    shutil.copytree(keys_dir, odd)
    for python, code, message in ((str(odd), 12, f"no interpreter {odd}"), (PYTHON, 13, f"no CURVE keys folder {odd}")):
        cluster = ClusterConfig.from_dict({
            "keys_dir": str(odd), "metrics_bind": "0.0.0.0",
            "hosts": [{"address": "h1", "services": ["replay", "learner"]},
                      {"address": "h2", "ssh_user": "dvc", "actors": 1, "python": python}]})
        command = host_check_command(cluster, cluster.hosts[1])
        shutil.rmtree(odd, ignore_errors=True)
        result = subprocess.run(["bash", "-c", command], capture_output=True, text=True, timeout=30)
        assert result.returncode == code and message in result.stderr, result.stderr
        shutil.copytree(keys_dir, odd)
    assert not pwned.exists()
