"""Planning a multi-host run and building its SSH commands.

A remote process is the coordinator's local ``ssh`` child: its stdout and stderr are the remote
process's (streamed into RUN_DIR/logs/NAME.stdout), its exit status is the remote process's, and the
supervisor restarts it like a local process when it dies.

Why a stdin watchdog and not ``ssh -tt``: on the remote host the service runs under
:data:`REMOTE_WRAPPER`, a small bash script that starts it in the background and reads the SSH
session's stdin. A line ``TERM`` (or ``KILL``) is passed on as that signal, which is how the
coordinator's "SIGTERM" reaches a remote process; end of input (the local ssh was killed, the
coordinator died, the connection dropped) sends SIGTERM and, after a grace period, SIGKILL. With
``-tt`` the remote side would get SIGHUP instead, which the services do not handle as a clean stop
(the learner would skip its final checkpoint), the pty would merge stderr into stdout and rewrite
line endings, and there would be no way to ask for SIGTERM through the session.
"""

from __future__ import annotations

import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import click

from disastervc.common.cluster.config import ClusterConfig
from disastervc.common.cluster.hosts import (
    HostConfig,
    first_metrics_port,
    process_cluster,
    scrape_address,
)
from disastervc.common.training.run_dir import EPISODES_DIR
from disastervc.common.wire.security import needs_curve
from disastervc.services.coordinator.supervisor import ProcessSpec

SSH_BASE_OPTIONS = ("-T", "-o", "BatchMode=yes", "-o", "ServerAliveInterval=5", "-o", "ServerAliveCountMax=3")
"""No pty; never prompt (key authentication only); give up on a dead connection within ~15 s."""
PROCESS_CONFIG_DIR = "process-config"
FINAL_METRICS_SUFFIX = ".final.prom"
"""RUN_DIR/metrics/NAME.final.prom: a process's metrics as it ended (``--final-metrics``), which the
coordinator reads into summary.json. On an SSH host the file is on that host's disk: the remote wrapper
prints it onto the session's stdout after the process ended, between :data:`FINAL_METRICS_BEGIN` and
:data:`FINAL_METRICS_END`, and the coordinator reads the last such block from RUN_DIR/logs/NAME.stdout."""
FINAL_METRICS_BEGIN = "# dvc-final-metrics begin"
FINAL_METRICS_END = "# dvc-final-metrics end"
REMOTE_WRAPPER = r"""
grace_ticks=$1; shift
exec 3<&0 </dev/null
trap '' USR1  # inherited as ignored until the service installs its own handler
"$@" &
pid=$!
trap - USR1
tick=0.5
while kill -0 "$pid" 2>/dev/null; do
    if read -r -t "$tick" line <&3; then
        case $line in
            TERM) kill -TERM "$pid" 2>/dev/null; tick=0.1 ;;
            KILL) kill -KILL "$pid" 2>/dev/null; tick=0.1 ;;
            USR1) kill -USR1 "$pid" 2>/dev/null ;;
        esac
    elif [ $? -le 128 ]; then
        kill -TERM "$pid" 2>/dev/null
        ticks=0
        while kill -0 "$pid" 2>/dev/null && [ "$ticks" -lt "$grace_ticks" ]; do
            sleep 0.2
            ticks=$((ticks + 1))
        done
        kill -KILL "$pid" 2>/dev/null
        break
    fi
done
wait "$pid"
status=$?
if [ -n "${DVC_FINAL_METRICS:-}" ] && [ -f "$DVC_FINAL_METRICS" ]; then
    echo "# dvc-final-metrics begin"
    cat "$DVC_FINAL_METRICS"
    echo "# dvc-final-metrics end"
    rm -f "$DVC_FINAL_METRICS"
fi
exit "$status"
"""
"""Runs ``"$@"`` with stdin lines TERM / KILL / USR1 as signals, and SIGTERM then SIGKILL (after
``grace_ticks`` x 0.2 s) at end of input; exits with the service's status, after printing the file
``$DVC_FINAL_METRICS`` names (the service's final metrics) between the FINAL_METRICS markers. A read times out every
0.5 s (0.1 s once asked to stop) so that the service exiting is noticed."""


class HostCheckError(click.ClickException):
    """A host cannot be reached over SSH, or lacks what its processes need."""


@dataclass(frozen=True)
class PlannedProcess:
    """One service process of a multi-host run, before it becomes a command line."""

    name: str
    service: str
    host: HostConfig
    module_args: tuple[str, ...]
    """Arguments after ``python -u -m``."""
    metrics_port: int
    cluster: ClusterConfig
    """The [cluster] settings this process runs with (its endpoints and /metrics interface)."""
    config_path: Path


def plan_processes(cluster: ClusterConfig, run_dir: Path, synchronous: bool) -> list[PlannedProcess]:
    """Replay, learner and actors on their hosts, with ports counted from the config's base ports
    (deterministic: a remote host's free ports cannot be probed from here). Actors are numbered
    across hosts in the order the hosts are listed."""
    planned: list[PlannedProcess] = []
    next_actor = 0
    for host in cluster.hosts:
        names: list[str] = [s for s in ("replay", "learner")
                            if s in host.services and not (synchronous and s == "replay")]
        if not synchronous:
            names += [f"actor{next_actor + k}" for k in range(host.actors)]
            next_actor += host.actors
        for name in names:
            planned.append(_planned(cluster, run_dir, host, name, first_metrics_port(cluster) + len(planned),
                                    synchronous))
    return planned


def _planned(cluster: ClusterConfig, run_dir: Path, host: HostConfig, name: str, metrics_port: int,
             synchronous: bool) -> PlannedProcess:
    service = name.rstrip("0123456789")
    config_path = run_dir / PROCESS_CONFIG_DIR / f"{name}.json"
    args: tuple[str, ...] = (f"disastervc.services.{service}", "--config", str(config_path),
                             "--metrics-port", str(metrics_port))
    if service == "actor":
        args += ("--actor-id", name[len("actor"):])
    if service == "learner" and synchronous:
        args += ("--synchronous",)
    args += ("--final-metrics", str(final_metrics_path(run_dir, name)))  # remote: printed back by the wrapper
    if not host.remote:  # remote logs come back through ssh's stdout
        args += ("--log-file", str(run_dir / "logs" / f"{name}.log"))
        if service == "actor":
            args += ("--episode-log", str(episode_log_path(run_dir, name)))
    return PlannedProcess(name, service, host, args, metrics_port, process_cluster(cluster, host), config_path)


def process_spec(planned: PlannedProcess, config_text: str, run_dir: Path, grace_s: float) -> ProcessSpec:
    """The supervisor's view of a planned process: a local command, or the ssh command running it."""
    host = planned.host
    python = host.python or sys.executable
    argv = (python, "-u", "-m", *planned.module_args)
    restart_extra = ("--resume",) if planned.service == "learner" else ()
    log_path = run_dir / "logs" / f"{planned.name}.stdout"
    address = scrape_address(planned.cluster, host)
    if not host.remote:
        return ProcessSpec(planned.name, planned.service, argv, log_path, planned.metrics_port, address,
                           restart_extra=restart_extra, cwd=host.workdir)
    command = remote_command(argv, planned.config_path, config_text, host.workdir, grace_s,
                             final_metrics_path(run_dir, planned.name))
    return ProcessSpec(planned.name, planned.service, ssh_argv(host, command), log_path, planned.metrics_port,
                       address, restart_extra=restart_extra, remote=host.destination)


def ssh_argv(host: HostConfig, remote_command_text: str) -> tuple[str, ...]:
    """``ssh`` (the system's OpenSSH client) running ``remote_command_text`` on ``host``."""
    return ("ssh", *SSH_BASE_OPTIONS, *host.ssh_options, "--", host.destination, remote_command_text)


def episode_log_path(run_dir: Path, name: str) -> Path:
    """Where the local actor ``name`` appends its finished episodes."""
    return run_dir / EPISODES_DIR / f"{name}.jsonl"


def final_metrics_path(run_dir: Path, name: str) -> Path:
    return run_dir / "metrics" / f"{name}{FINAL_METRICS_SUFFIX}"


def final_metrics_from_log(log_text: str) -> str | None:
    """The last block of final metrics a remote wrapper printed into a process's stdout log, if any."""
    begin = log_text.rfind(FINAL_METRICS_BEGIN + "\n")
    end = log_text.find(FINAL_METRICS_END, begin)
    if begin < 0 or end < 0:
        return None
    return log_text[begin + len(FINAL_METRICS_BEGIN) + 1:end]


def remote_command(argv: tuple[str, ...], config_path: Path, config_text: str, workdir: str | None,
                   grace_s: float, final_metrics: Path | None = None) -> str:
    """The command line the remote login shell runs: write the process's config file (the run
    directory is the same absolute path on every host), then run ``argv`` under REMOTE_WRAPPER.
    Anything ssh appends (the supervisor's restart flags) becomes more arguments of ``argv``."""
    quote = shlex.quote
    steps = [f"cd {quote(workdir)}"] if workdir else []
    steps += [f"mkdir -p {quote(str(config_path.parent))}",
              f"printf '%s\\n' {quote(config_text)} > {quote(str(config_path))}",
              " ".join([*([f"DVC_FINAL_METRICS={quote(str(final_metrics))}"] if final_metrics else []),
                        "exec", "bash", "-c", quote(REMOTE_WRAPPER), "dvc-remote", str(max(1, round(grace_s * 5))),
                        *map(quote, argv)])]
    return " && ".join(steps)


def host_check_command(cluster: ClusterConfig, host: HostConfig) -> str:
    """The remote shell's checks of ``host``: bash, its interpreter, the CURVE keys folder, its workdir.
    Every configured path is quoted, in the test and in the message alike."""
    quote = shlex.quote
    python = host.python or sys.executable
    checks = ["command -v bash >/dev/null || { echo 'no bash' >&2; exit 11; }",
              f"test -x {quote(python)} || {{ echo {quote(f'no interpreter {python}')} >&2; exit 12; }}"]
    if needs_curve(process_cluster(cluster, host)) and cluster.keys_dir:
        checks.append(f"test -d {quote(cluster.keys_dir)} || "
                      f"{{ echo {quote(f'no CURVE keys folder {cluster.keys_dir}')} >&2; exit 13; }}")
    if host.workdir:
        checks.insert(0, f"cd {quote(host.workdir)} || exit 14")
    return " && ".join(checks)


def check_remote_hosts(cluster: ClusterConfig, timeout_s: float = 30.0) -> None:
    """Before anything starts: each SSH host answers (BatchMode), has bash and its interpreter, and
    the CURVE keys folder where the config says; HostCheckError naming the host otherwise."""
    for host in cluster.hosts:
        if not host.remote:
            continue
        argv = ("ssh", *SSH_BASE_OPTIONS, "-o", "ConnectTimeout=10", *host.ssh_options, "--", host.destination,
                host_check_command(cluster, host))
        try:
            result = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s,
                                    stdin=subprocess.DEVNULL)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise HostCheckError(f"host {host.address}: ssh {host.destination} failed: {exc}") from None
        if result.returncode != 0:
            detail = result.stderr.strip().splitlines()[-1] if result.stderr.strip() else f"exit {result.returncode}"
            raise HostCheckError(f"host {host.address}: ssh {host.destination} check failed: {detail}")
