"""The ``[cluster]`` table: endpoints, socket options and supervision settings of a distributed run.

Endpoints are ZeroMQ addresses. Who binds and who connects::

    trajectories   replay binds PULL      actors connect PUSH     (actor -> replay)
    batches        replay binds ROUTER    learner connects DEALER (learner asks, replay answers)
    weights        learner binds PUB      actors connect SUB      (learner -> actors)

Every socket uses CURVE (encryption plus allow-listed client keys, see
:mod:`disastervc.common.wire.security`) whenever an endpoint leaves loopback, unless told otherwise.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal

from disastervc.common.cluster.hosts import HostConfig, check_hosts
from disastervc.common.config.loader import build_dataclass
from disastervc.common.wire.schemas import MAX_HELD_BATCHES
from disastervc.common.wire.security import check_curve_settings
from disastervc.common.wire.sockets import SocketConfig

ENDPOINT_SCHEMES = ("tcp", "ipc", "inproc")


def check_endpoint(name: str, address: object) -> None:
    """ValueError naming ``name`` unless ``address`` is a ZeroMQ address the services can bind and
    connect: tcp://HOST:PORT with PORT in 1..65535, ipc://PATH or inproc://NAME."""
    example = "e.g. tcp://127.0.0.1:5555"
    if not isinstance(address, str) or "://" not in address:
        raise ValueError(f"{name} must be a ZeroMQ address ({example}), got {address!r}")
    scheme, _, rest = address.partition("://")
    if scheme not in ENDPOINT_SCHEMES:
        raise ValueError(f"{name} = {address}: the scheme must be {', '.join(s + '://' for s in ENDPOINT_SCHEMES)}"
                         f", not {scheme}:// ({example})")
    if scheme != "tcp":
        return
    host, colon, port = rest.rpartition(":")
    if not colon or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"{name} = {address}: a tcp address needs a host and a port from 1 to 65535 ({example})")


@dataclass(frozen=True)
class ClusterConfig:
    """How the services talk and how the coordinator supervises them."""

    trajectories: str = "tcp://127.0.0.1:5555"
    """Replay's PULL endpoint for actors' trajectory batches."""
    batches: str = "tcp://127.0.0.1:5556"
    """Replay's ROUTER endpoint the learner asks for batches on."""
    weights: str = "tcp://127.0.0.1:5557"
    """Learner's PUB endpoint for versioned weights."""
    curve: Literal["auto", "on", "off"] = "auto"
    """CURVE on every socket: "auto" whenever any endpoint is not loopback (127.0.0.0/8, ::1, localhost,
    ipc://, inproc://), "on" always, "off" never (with a non-loopback endpoint only together with
    ``insecure_allow_plaintext``)."""
    keys_dir: str | None = None
    """Folder made by ``dvc-cluster keys DIR``; required whenever CURVE is on."""
    weights_key_file: str | None = None
    """A key file (mode 0600) the learner signs its weights with and actors check them by (HMAC-SHA256);
    None: unsigned. ``dvc-cluster up`` on one host makes one per run, RUN_DIR/weights.key."""
    insecure_allow_plaintext: bool = False
    """Accept curve = "off" with endpoints off loopback: anyone on the path may read and inject messages."""
    sockets: SocketConfig = field(default_factory=SocketConfig)
    """High-water marks, LINGER, MAXMSGSIZE, timeouts, heartbeats and reconnect backoff."""
    republish_interval_s: float = 2.0
    """The learner re-sends its latest weights this often, so actors that join late get them."""
    batch_prefetch: int = 2
    """Batch requests the learner keeps outstanding, so a batch is in flight while it updates."""
    learner_held_batches: int | None = None
    """Batches the learner keeps after their first use, so the replay can send later uses as their id
    alone (``batch_repeat``) instead of the whole batch again; at most MAX_HELD_BATCHES (256), the ids
    a request may list. None: b_M + batch_prefetch + 2 where the algorithm replays (RER; every batch
    the replay still holds is then among them), 0 where it does not; 0 turns it off. Memory: that
    many batches (32 MB each on city-earthquake)."""
    max_trajectory_sequences: int = 0
    """B, the sequences one trajectory message may carry; a larger one is rejected. 0: what an actor
    steps by default (``train.envs_per_actor``, or one learner batch's sequences); raise it for actors
    started with a larger ``--envs``."""
    intake_window_batches: int = 32
    """Per-actor fairness of the replay's intake: the last this-many batches taken into the RER are counted
    by actor, and an actor over its share of them gets a free slot only when no other actor's batch waits
    (see ``intake_max_share``); 0 turns it off (ZeroMQ's per-connection fair queueing alone)."""
    intake_max_share: float = 1.25
    """An actor's share of ``intake_window_batches``: this times an equal share among the actors seen in the
    window (1.25 with two actors: 20 of 32). Above it, one batch of the actor is set aside and what else it
    sends is refused (``dvc_replay_intake_batches_total{outcome="refused"}``) while another actor's waits."""
    weights_wait_s: float = 120.0
    """How long a new actor waits for its first weights before it gives up (exit status 3)."""
    restart_budget: int = 5
    """Restarts of crashed processes the coordinator allows per service before it gives up."""
    restart_backoff_s: float = 1.0
    """First delay before a restart; doubles on each further restart of the same process."""
    stop_timeout_s: float = 8.0
    """SIGTERM, then SIGKILL after this long: every process is gone within it."""
    stop_flush_s: float = 0.5
    """At a stop, how long an actor waits for the trajectory batches it queued to leave (LINGER on its
    close), and how long the replay, told first that the run stops, goes on reading after the last one
    arrived (at most stop_timeout_s / 2 after its own SIGTERM); what arrives then is counted as in flight
    at the stop (``batches_in_flight_at_stop`` in summary.json), not lost, and not stored."""
    stall_timeout_s: float = 300.0
    """The coordinator fails a run whose env steps have not moved for this long (every actor blocked:
    a replay gone for good, a learner that takes nothing), instead of waiting forever."""
    scrape_interval_s: float = 1.0
    """How often the coordinator reads its processes' metrics for progress and the budget."""
    metrics_host: str = "127.0.0.1"
    """Interface the /metrics endpoints bind to (loopback unless told otherwise)."""
    base_metrics_port: int = 0
    """0: the coordinator picks free ports; otherwise processes get consecutive ports from here."""
    actor_threads: int = 1
    """torch threads per actor: inference on small batches gains nothing from more, and actors
    competing for cores with the learner slow everyone."""
    learner_threads: int = 0
    """torch threads of the learner; 0 means the cores left after one per actor (at least 1)."""
    hosts: tuple[HostConfig, ...] = ()
    """The machines of a multi-host run (``[[cluster.hosts]]``, see :mod:`disastervc.common.cluster.hosts`):
    which runs the replay, the learner and how many actors, reached over SSH. Empty: every process on
    this host, on the endpoints above."""
    base_port: int = 5555
    """With hosts: the replay binds trajectories on base_port and batches on base_port + 1 of its
    address, the learner weights on base_port + 2 of its own; /metrics ports follow from base_port + 3
    (or from base_metrics_port when set)."""
    metrics_bind: str | None = None
    """With hosts: the interface the /metrics endpoints of remote hosts bind to ("0.0.0.0": all; or
    per host ``metrics_bind``). Required for hosts reached over SSH, since loopback is not scrapable."""

    def __post_init__(self) -> None:
        for name in ("trajectories", "batches", "weights"):
            check_endpoint(f"cluster.{name}", getattr(self, name))
        if self.weights_key_file is not None and (not isinstance(self.weights_key_file, str)
                                                  or not self.weights_key_file.strip()):
            raise ValueError(f"cluster.weights_key_file must be a file path or unset, got {self.weights_key_file!r}")
        check_curve_settings(self)
        check_hosts(self)  # hosts, ports, and CURVE on the endpoints a multi-host run really binds
        for name in ("republish_interval_s", "weights_wait_s", "restart_backoff_s", "stop_timeout_s",
                     "stop_flush_s", "scrape_interval_s", "stall_timeout_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < math.inf:
                raise ValueError(f"cluster.{name} must be a finite number of seconds > 0, got {value!r}")
        at_least_one = ("batch_prefetch", "actor_threads")
        for name in ("batch_prefetch", "restart_budget", "base_metrics_port", "actor_threads", "learner_threads",
                     "max_trajectory_sequences", "intake_window_batches"):
            value = getattr(self, name)
            minimum = 1 if name in at_least_one else 0
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise ValueError(f"cluster.{name} must be an integer >= {minimum}, got {value!r}")

        share = self.intake_max_share
        if isinstance(share, bool) or not isinstance(share, int | float) or not 1.0 <= share < math.inf:
            raise ValueError(f"cluster.intake_max_share must be a finite number >= 1 (times an equal share of "
                             f"the intake), got {share!r}")
        held = self.learner_held_batches
        if held is not None and (isinstance(held, bool) or not isinstance(held, int)
                                 or not 0 <= held <= MAX_HELD_BATCHES):
            raise ValueError(f"cluster.learner_held_batches must be an integer from 0 to {MAX_HELD_BATCHES} "
                             f"(what a batch request may list), or unset; got {held!r}")

    def actor_count(self, train_actors: int) -> int:
        """Actors of the run: the hosts' where hosts are listed, else ``train.actors``. Actor ids are
        0 .. count - 1, and a trajectory naming another is rejected."""
        return sum(host.actors for host in self.hosts) if self.hosts else train_actors

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any], where: str = "cluster") -> ClusterConfig:
        return build_dataclass(cls, values, where)
