"""The hosts of a multi-host run: ``[[cluster.hosts]]`` tables, one per machine.

Each host names the address the other hosts reach it at, how the coordinator gets there (SSH as
``ssh_user``, or nobody: the coordinator's own host) and what it runs::

    [[cluster.hosts]]
    address = "10.10.0.1"            # where the others reach its services
    ssh_user = "root"                # omitted: this host, started without SSH
    services = ["replay", "learner"]
    [[cluster.hosts]]
    address = "10.10.0.2"
    ssh_user = "root"
    actors = 2

Ports come from ``cluster.base_port`` (free-port probing cannot work on another machine): the replay
binds ``tcp://<its address>:base_port`` (trajectories) and ``base_port + 1`` (batches), the learner
``tcp://<its address>:base_port + 2`` (weights); the /metrics endpoints take consecutive ports from
``cluster.base_metrics_port`` (or, when that is 0, from ``base_port + 3``).
"""

from __future__ import annotations

import ipaddress
import re
from collections import Counter
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

from disastervc.common.wire.security import host_is_loopback

if TYPE_CHECKING:  # config.py imports this module
    from disastervc.common.cluster.config import ClusterConfig

HOST_SERVICES = ("replay", "learner")
WILDCARD_BINDS = ("0.0.0.0", "::", "*")
ENDPOINT_OFFSETS = {"trajectories": 0, "batches": 1, "weights": 2}
"""Port of each endpoint relative to ``cluster.base_port``."""
METRICS_OFFSET = 3
_HOST_NAME = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9.-]{0,252})$")
_USER_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_.-]{0,63}$")
"""A POSIX user name: it never starts with '-', so ssh cannot read it as an option."""


@dataclass(frozen=True)
class HostConfig:
    """One machine of a multi-host run."""

    address: str
    """IP address or name the other hosts (and the coordinator) reach this host's services at; the
    replay and learner bind on it, so it must be one of this host's own addresses."""
    ssh_user: str | None = None
    """Log in as this user with the system's OpenSSH client (key authentication, BatchMode);
    None: the coordinator's own host, whose processes start without SSH."""
    services: tuple[str, ...] = ()
    """Which of "replay" and "learner" run here (exactly one host runs each)."""
    actors: int = 0
    """Actor processes on this host (numbered across hosts in the order the hosts are listed)."""
    ssh_options: tuple[str, ...] = ()
    """Extra ``ssh`` arguments, e.g. ["-i", "key", "-o", "StrictHostKeyChecking=accept-new"]."""
    python: str | None = None
    """The interpreter on this host; None: the coordinator's own sys.executable path (a shared
    install, NFS, or an identical virtual environment at the same path)."""
    workdir: str | None = None
    """Folder the processes start in on this host; None: the SSH login's home (or, locally, the
    coordinator's working directory). The run directory is the same absolute path on every host."""
    metrics_bind: str | None = None
    """Interface this host's /metrics endpoints bind to; None: ``cluster.metrics_bind``. "0.0.0.0"
    (or "::") binds every interface and the coordinator scrapes ``address``."""

    def __post_init__(self) -> None:
        if not isinstance(self.address, str) or not (_HOST_NAME.match(self.address) or _is_ip(self.address)):
            raise ValueError(f"host address must be an IP address or a host name, got {self.address!r}")
        where = f"host {self.address}"
        for name in ("ssh_user", "python", "workdir", "metrics_bind"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, str) or not value.strip()):
                raise ValueError(f"{where}: {name} must be a non-empty string or omitted, got {value!r}")
        if self.ssh_user is not None and not _USER_NAME.match(self.ssh_user):
            raise ValueError(f"{where}: ssh_user must be a plain user name (letters, digits, '_', '.', '-', "
                             f"not first), got {self.ssh_user!r}")
        if self.python is not None and not self.python.startswith("/"):
            raise ValueError(f"{where}: python must be an absolute path, got {self.python!r}")
        unknown = [s for s in self.services if s not in HOST_SERVICES]
        if not isinstance(self.services, tuple) or unknown or len(set(self.services)) != len(self.services):
            raise ValueError(f"{where}: services must list each of {', '.join(HOST_SERVICES)} at most once, "
                             f"got {list(self.services)!r}")
        if isinstance(self.actors, bool) or not isinstance(self.actors, int) or self.actors < 0:
            raise ValueError(f"{where}: actors must be an integer >= 0, got {self.actors!r}")
        if not isinstance(self.ssh_options, tuple) or not all(isinstance(o, str) for o in self.ssh_options):
            raise ValueError(f"{where}: ssh_options must be a list of strings, got {self.ssh_options!r}")
        if self.ssh_user is None and self.ssh_options:
            raise ValueError(f"{where}: ssh_options are set but ssh_user is not: a host without ssh_user "
                             "is the coordinator's own host and is not reached over SSH")
        if not self.services and self.actors == 0:
            raise ValueError(f"{where}: runs nothing; give it services = [\"replay\"|\"learner\"] or actors >= 1")

    @property
    def remote(self) -> bool:
        """Reached over SSH (otherwise the coordinator's own host)."""
        return self.ssh_user is not None

    @property
    def destination(self) -> str:
        """``user@address`` for ssh."""
        return f"{self.ssh_user}@{self.address}"


def host_running(hosts: tuple[HostConfig, ...], service: str) -> HostConfig:
    """The host whose ``services`` include ``service`` (validated to be exactly one)."""
    return next(host for host in hosts if service in host.services)


def host_endpoints(cluster: ClusterConfig) -> dict[str, str]:
    """The three ZeroMQ endpoints of a multi-host run: on the replay's and the learner's addresses."""
    replay = host_running(cluster.hosts, "replay")
    learner = host_running(cluster.hosts, "learner")
    owners = {"trajectories": replay, "batches": replay, "weights": learner}
    return {name: f"tcp://{_tcp_host(owners[name].address)}:{cluster.base_port + offset}"
            for name, offset in ENDPOINT_OFFSETS.items()}


def metrics_bind_of(cluster: ClusterConfig, host: HostConfig) -> str:
    """The interface the /metrics endpoints of ``host``'s processes bind to."""
    return host.metrics_bind or cluster.metrics_bind or "127.0.0.1"


def scrape_address(cluster: ClusterConfig, host: HostConfig) -> str:
    """Where the coordinator reads ``host``'s /metrics: its address when bound to every interface."""
    bind = metrics_bind_of(cluster, host)
    return host.address if bind in WILDCARD_BINDS else bind


def process_cluster(cluster: ClusterConfig, host: HostConfig) -> ClusterConfig:
    """The [cluster] settings a process on ``host`` runs with: the multi-host endpoints, its /metrics
    interface, and no hosts (a service knows only its endpoints). Validated like any ClusterConfig."""
    endpoints = host_endpoints(cluster)
    return replace(cluster, hosts=(), metrics_host=metrics_bind_of(cluster, host),
                   trajectories=endpoints["trajectories"], batches=endpoints["batches"], weights=endpoints["weights"])


def first_metrics_port(cluster: ClusterConfig) -> int:
    return cluster.base_metrics_port or cluster.base_port + METRICS_OFFSET


def check_hosts(cluster: ClusterConfig) -> None:
    """ValueError naming the field when the hosts of a multi-host run cannot work together."""
    hosts = cluster.hosts
    if isinstance(cluster.base_port, bool) or not isinstance(cluster.base_port, int) or \
            not 1 <= cluster.base_port <= 65535 - METRICS_OFFSET:
        raise ValueError(f"cluster.base_port must be an integer in 1..{65535 - METRICS_OFFSET}, "
                         f"got {cluster.base_port!r}")
    if cluster.metrics_bind is not None and (not isinstance(cluster.metrics_bind, str) or not cluster.metrics_bind):
        raise ValueError(f"cluster.metrics_bind must be an interface address like \"0.0.0.0\", "
                         f"got {cluster.metrics_bind!r}")
    if not hosts:
        return
    if not isinstance(hosts, tuple) or not all(isinstance(h, HostConfig) for h in hosts):
        raise ValueError("cluster.hosts must be a list of host tables ([[cluster.hosts]])")
    for service in HOST_SERVICES:
        running = [h.address for h in hosts if service in h.services]
        if len(running) != 1:
            found = f"found {len(running)}: {', '.join(running)}" if running else "found none"
            raise ValueError(f"cluster.hosts: exactly one host must run the {service} "
                             f"(services = [\"{service}\", ...]); {found}")
    repeated = sorted(address for address, n in Counter(h.address for h in hosts).items() if n > 1)
    if repeated:
        raise ValueError(f"cluster.hosts: each host needs its own address; {', '.join(repeated)} "
                         "is listed more than once")
    n_processes = len(HOST_SERVICES) + sum(h.actors for h in hosts)
    if first_metrics_port(cluster) + n_processes > 65536:
        raise ValueError(f"cluster.base_metrics_port / base_port: {n_processes} /metrics ports from "
                         f"{first_metrics_port(cluster)} on do not fit below 65536")
    for index, host in enumerate(hosts):
        _check_metrics_bind(cluster, host, index)
    # the processes' own settings: validating them checks CURVE on the endpoints they really use
    process_cluster(cluster, hosts[0])


def _check_metrics_bind(cluster: ClusterConfig, host: HostConfig, index: int) -> None:
    if not host.remote:
        return
    bind = host.metrics_bind or cluster.metrics_bind
    if bind is None:
        raise ValueError(f"cluster.hosts[{index}] ({host.address}) is reached over SSH, but neither "
                         f"cluster.hosts[{index}].metrics_bind nor cluster.metrics_bind is set: its /metrics "
                         f"endpoints would bind to loopback, where the coordinator cannot scrape them. Set "
                         f"metrics_bind = \"{host.address}\" (that host only) or \"0.0.0.0\" (every interface)")
    if host_is_loopback(bind):
        raise ValueError(f"cluster.hosts[{index}] ({host.address}): metrics_bind = {bind!r} is loopback on a host "
                         "reached over SSH: the coordinator could not scrape it")


def _is_ip(address: str) -> bool:
    try:
        ipaddress.ip_address(address)
    except ValueError:
        return False
    return True


def _tcp_host(address: str) -> str:
    try:
        return f"[{address}]" if ipaddress.ip_address(address).version == 6 else address
    except ValueError:
        return address


def hosts_summary(hosts: tuple[HostConfig, ...]) -> list[dict[str, Any]]:
    """What runs where, for logs and summary.json."""
    return [{"address": h.address, "ssh": h.destination if h.remote else None, "services": list(h.services),
             "actors": h.actors} for h in hosts]
