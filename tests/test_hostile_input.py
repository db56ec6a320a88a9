"""Hostile input to running services: a real dvc-replay and a real dvc-actor process get malformed
messages of every kind over real sockets; each must be rejected and counted by reason on /metrics,
and the service must go on serving without losing what it holds."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from wire_helpers import TINY_ACTION_COMPONENTS as N_ACTION_COMPONENTS
from wire_helpers import TINY_OBS_SHAPE as OBS_SHAPE
from wire_helpers import TINY_UNROLL_LENGTH as STEPS
from wire_helpers import trajectory_arrays as any_length_trajectory
from zmq.utils.monitor import recv_monitor_message

from disastervc.common.algos.config import make_algo_config
from disastervc.common.algos.policy import ActorPolicy
from disastervc.common.wire.protocol import decode, encode
from disastervc.common.wire.schemas import batch_schema, trajectory_schema
from disastervc.common.wire.sockets import SocketConfig, make_socket, recv_message, send_message
from disastervc.services.coordinator.cluster import free_port
from disastervc.services.coordinator.scrape import Samples, parse_samples, scrape_text, total

pytestmark = pytest.mark.slow
N_UVS, ACTION_DIMS = 2, (5, 8, 5)
HELD_BATCHES = 3
ACTORS = 6
"""The run's actor count: actor ids 0-5 are valid, the hostile messages' 5 among them."""


def trajectory_arrays(reward: float = 0.0, steps: int = STEPS, sequences: int = 1) -> dict[str, np.ndarray]:
    """A trajectory of the unroll length the services of a tiny-scene run expect."""
    return any_length_trajectory(reward, steps, sequences)


class Seq:
    def __init__(self) -> None:
        self.value = 0

    def __call__(self) -> int:
        self.value += 1
        return self.value


def repacked(frames: list, **changes) -> list:
    """``frames`` with header fields replaced (the arrays are left alone)."""
    header = msgpack.unpackb(bytes(frames[0]), raw=False)
    header.update(changes)
    return [msgpack.packb(header, use_bin_type=True), *frames[1:]]


def with_descriptor(frames: list, index: int, **changes) -> list:
    header = msgpack.unpackb(bytes(frames[0]), raw=False)
    header["arrays"][index].update(changes)
    return [msgpack.packb(header, use_bin_type=True), *frames[1:]]


def hostile_trajectories(seq: Seq) -> list[tuple[str, list]]:
    """(expected reason, frames) for every kind of malformed trajectory message."""
    meta = {"actor_id": 5, "episodes": []}

    def good(**overrides) -> list:
        arrays = {**trajectory_arrays(9.0), **overrides}
        return [bytes(frame) for frame in encode("trajectory", arrays, meta, seq(), "hostile")]

    nan_rewards, inf_obs = trajectory_arrays(9.0)["rewards"].copy(), trajectory_arrays(9.0)["obs"].copy()
    nan_rewards[0, 0], inf_obs[1, 0, 0, 0, 0, 0] = np.nan, np.inf
    bad_bools = good()
    bad_bools[5] = b"\x02" * len(bad_bools[5])  # dones: a bool byte that is not 0 or 1
    missing = {k: v for k, v in trajectory_arrays(9.0).items() if k != "dones"}
    return [
        ("truncated", good()[:-1]),
        ("extra_frames", [*good(), b"\x00" * 8]),
        ("version", repacked(good(), v=2)),
        ("kind", repacked(good(), kind="weights")),
        ("dtype", with_descriptor(good(), 0, dtype="|O")),  # not on the allow-list (pickled objects)
        ("dtype", good(rewards=np.zeros((STEPS, 1), dtype=np.float64))),  # allowed, but not for rewards
        ("dtype", bad_bools),
        ("nbytes", [*good()[:1], good()[1][:-4], *good()[2:]]),
        ("nbytes", with_descriptor(good(), 2, nbytes=999)),
        ("shape", good(rewards=np.zeros((STEPS, 2), dtype=np.float32))),  # B disagrees with the other arrays
        ("shape", with_descriptor(good(), 2, shape=[-1, 1])),
        ("nonfinite", good(rewards=nan_rewards)),
        ("nonfinite", good(obs=inf_obs)),
        ("too_large", repacked(good(), meta={"actor_id": 5, "episodes": ["x" * (2**20 + 10)]})),
        ("header", repacked(good(), meta={"actor_id": 5, "episodes": list(range(100_000))})),  # huge container
        ("header", [b"\xdd\xff\xff\xff\xff", *good()[1:]]),  # claims a 4-billion-entry array
        ("header", [b"\xdf\xff\xff\xff\xff\x01"]),  # claims a 4-billion-entry map
        ("header", [np.random.default_rng(1).bytes(300)]),
        ("header", [b""]),
        ("meta", repacked(good(), meta={"actor_id": "zero", "episodes": []})),
        ("missing_array", [bytes(f) for f in encode("trajectory", missing, meta, seq(), "hostile")]),
        ("unexpected_array", good(secret=np.zeros(3, dtype=np.float32))),
        ("invalid", good(behaviour_logp=np.full((STEPS, 1), 0.5, dtype=np.float32))),  # log-probability > 0
        ("range", [bytes(f) for f in encode("trajectory", trajectory_arrays(9.0, steps=0), meta, seq(),
                                            "hostile")]),  # no steps at all
        *poisoned_trajectories(seq),
    ]


def poisoned_trajectories(seq: Seq) -> list[tuple[str, list]]:
    """Well-formed trajectories, finite everywhere, with values or sizes no honest actor sends."""
    good = trajectory_arrays(9.0)

    def sent(meta: dict | None = None, **arrays) -> list:
        return [bytes(f) for f in encode("trajectory", {**good, **arrays}, meta or {"actor_id": 1, "episodes": []},
                                         seq(), "hostile")]

    return [
        ("range", sent(obs=np.full_like(good["obs"], 1e30))),
        ("range", sent(rewards=np.full_like(good["rewards"], 1e20))),
        ("range", sent(behaviour_logp=np.full_like(good["behaviour_logp"], -1e30))),
        ("range", sent(weight_version=np.full_like(good["weight_version"], -2**62))),
        ("range", sent({"actor_id": 999, "episodes": []})),
        ("range", sent({"actor_id": -7, "episodes": []})),
        ("range", [bytes(f) for f in encode("trajectory", trajectory_arrays(9.0, steps=2 * STEPS), {"actor_id": 1,
                                            "episodes": []}, seq(), "hostile")]),  # T is the unroll length
    ]  # a B above the bound makes the observation frame larger than libzmq lets in: see the next test


def hostile_requests(seq: Seq) -> list[tuple[str, list]]:
    """(expected reason, frames) of malformed batch requests to the replay's ROUTER."""
    def request(**meta) -> list:
        return [bytes(f) for f in encode("batch_request", {}, meta, seq(), "hostile")]
    return [
        ("meta", request()),
        ("meta", request(batch_size="all")),
        ("kind", [bytes(f) for f in encode("weights", {}, {}, seq(), "hostile")]),
        # each frame under the socket's 64 KiB frame cap (a larger one is dropped by libzmq), the sum over
        ("too_large", [*request(batch_size=1), b"\x00" * 40_000, b"\x00" * 30_000]),
        ("version", repacked(request(batch_size=1), v=0)),
        ("header", [b"\x93\x01\x02"]),
    ]


random_frames = st.lists(st.binary(max_size=512), min_size=1, max_size=8)


def rejected(samples: Samples) -> Counter:
    return Counter({labels["reason"]: int(value) for labels, value in samples.get("dvc_messages_rejected_total", ())})


def wait_for_metrics(port: int, predicate, timeout_s: float, what: str) -> Samples:
    deadline = time.monotonic() + timeout_s
    samples: Samples = {}
    while time.monotonic() < deadline:
        text = scrape_text("127.0.0.1", port)
        samples = parse_samples(text) if text else {}
        if samples and predicate(samples):
            return samples
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; last rejections "
                         f"{rejected(samples)}")


class Service:
    """One real service process started by its own command, with a /metrics port."""

    def __init__(self, tmp_path: Path, module: str, endpoints: dict[str, str], *extra: str) -> None:
        self.metrics_port = free_port()
        self.log_path = tmp_path / f"{module}.log"
        config = tmp_path / f"{module}.toml"
        config.write_text(f'[train]\nscene = "tiny"\nactors = {ACTORS}\n[cluster]\nweights_wait_s = 60.0\n')
        flags = [f"--{name}={address}" for name, address in endpoints.items()]
        self.process = subprocess.Popen(
            [sys.executable, "-m", f"disastervc.services.{module}", "--config", str(config), *flags,
             "--metrics-port", str(self.metrics_port), "--log-file", str(self.log_path), *extra],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def stop(self) -> int:
        self.process.send_signal(signal.SIGTERM)
        return self.process.wait(timeout=30)

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait(timeout=10)


@pytest.fixture
def context():
    ctx = zmq.Context()
    yield ctx
    ctx.destroy(linger=0)


def endpoints() -> dict[str, str]:
    return {name: f"tcp://127.0.0.1:{free_port()}" for name in ("trajectories", "batches", "weights")}


def test_replay_rejects_and_counts_hostile_input_and_loses_no_held_batch(tmp_path: Path, context) -> None:
    addresses = endpoints()
    replay = Service(tmp_path, "replay", addresses, "--bm", "8", "--bk", "1")
    seq = Seq()
    push = make_socket(context, zmq.PUSH, SocketConfig(send_hwm=64), connect=addresses["trajectories"])
    hostile_dealer = make_socket(context, zmq.DEALER, SocketConfig(), connect=addresses["batches"])
    learner = make_socket(context, zmq.DEALER, SocketConfig(), connect=addresses["batches"])
    sockets = (push, hostile_dealer, learner)
    try:
        for index in range(HELD_BATCHES):
            assert send_message(push, encode("trajectory", trajectory_arrays(float(index)),
                                             {"actor_id": index, "episodes": []}, seq(), "actor"))
        wait_for_metrics(replay.metrics_port, lambda s: total(s, "dvc_trajectory_batches_received_total")
                         == HELD_BATCHES, 60, "the valid batches")
        trajectories, requests = hostile_trajectories(seq), hostile_requests(seq)
        for _, frames in trajectories:
            assert send_message(push, frames)
        for _, frames in requests:
            assert send_message(hostile_dealer, frames)
        sent_random = []

        @settings(max_examples=60, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        @given(st.one_of(random_frames, random_frames.map(lambda fs: [trajectories[0][1][0], *fs])))
        def push_random(frames: list[bytes]) -> None:
            assert send_message(push, frames)
            sent_random.append(len(frames))

        push_random()
        expected = Counter(reason for reason, _ in trajectories + requests)
        n_hostile = len(trajectories) + len(requests) + len(sent_random)
        samples = wait_for_metrics(replay.metrics_port, lambda s: sum(rejected(s).values()) >= n_hostile, 30,
                                   "every hostile message to be counted")
        time.sleep(0.5)
        samples = parse_samples(scrape_text("127.0.0.1", replay.metrics_port))
        counted = rejected(samples)
        assert sum(counted.values()) == n_hostile  # every one refused, none accepted
        random_reasons = counted - expected
        assert all(counted[reason] >= want for reason, want in expected.items()), (counted, expected)
        assert sum(random_reasons.values()) == len(sent_random)
        assert total(samples, "dvc_trajectory_batches_received_total") == HELD_BATCHES
        assert replay.process.poll() is None
        # the learner side still gets every batch the replay held before the attack, each once (b_K = 1)
        for _ in range(HELD_BATCHES + 1):
            send_message(learner, encode("batch_request", {}, {"batch_size": 1}, seq(), "learner"))
        served = [decode(recv_message(learner, 5000), batch_schema(OBS_SHAPE, N_ACTION_COMPONENTS))
                  for _ in range(HELD_BATCHES)]
        assert sorted(m.meta["actor_id"] for m in served) == list(range(HELD_BATCHES))
        assert sorted(float(m.arrays["rewards"][0, 0]) for m in served) == [0.0, 1.0, 2.0]
        assert recv_message(learner, 500) is None  # nothing hostile was stored
        assert replay.stop() == 0
    finally:
        for sock in sockets:
            sock.close(linger=0)
        replay.kill()


def peak_rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise AssertionError(f"no VmHWM in /proc/{pid}/status")


def dropped_by_the_peer(sock: zmq.Socket, frames: list, timeout_s: float = 30.0) -> bool:
    """Send ``frames`` on ``sock``; whether the peer then closed the connection (a monitor event)."""
    monitor = sock.get_monitor_socket(zmq.EVENT_DISCONNECTED)
    try:
        assert send_message(sock, frames)
        return monitor.poll(int(timeout_s * 1000)) != 0 and recv_monitor_message(monitor)["event"] == \
            zmq.EVENT_DISCONNECTED
    finally:
        sock.disable_monitor()
        monitor.close(linger=0)


def test_replay_refuses_frames_larger_than_an_honest_trajectory_before_holding_them(tmp_path: Path,
                                                                                    context) -> None:
    """One message of 6 frames of 32 MiB (each frame was allowed up to 256 MiB): libzmq drops the peer at
    the first frame's length, so the replay's peak memory does not grow by the 192 MiB it would hold.
    B = 11 sequences (the bound is 10) makes an observation frame too large the same way. An honest
    trajectory still gets in."""
    addresses = endpoints()
    replay = Service(tmp_path, "replay", addresses)
    attacker, wide_sender, actor = (make_socket(context, zmq.PUSH, SocketConfig(), connect=addresses["trajectories"])
                                    for _ in range(3))
    seq = Seq()
    try:
        wait_for_metrics(replay.metrics_port, lambda s: "dvc_trajectory_batches_received_total" in s, 60,
                         "the replay to serve metrics")
        before = peak_rss_bytes(replay.process.pid)
        assert dropped_by_the_peer(attacker, [np.zeros(32 * 2**20, dtype=np.uint8).data] * 6)
        wide = encode("trajectory", trajectory_arrays(1.0, sequences=11), {"actor_id": 1, "episodes": []}, seq(),
                      "hostile")
        assert dropped_by_the_peer(wide_sender, wide)
        assert send_message(actor, encode("trajectory", trajectory_arrays(2.0), {"actor_id": 0, "episodes": []},
                                          seq(), "actor"))
        samples = wait_for_metrics(replay.metrics_port, lambda s: total(s, "dvc_trajectory_batches_received_total")
                                   == 1, 60, "the honest trajectory")
        assert sum(rejected(samples).values()) == 0  # neither reached decode
        assert peak_rss_bytes(replay.process.pid) - before < 64 * 2**20
        assert replay.stop() == 0
    finally:
        for sock in (attacker, wide_sender, actor):
            sock.close(linger=0)
        replay.kill()


def policy_weights() -> dict[str, np.ndarray]:
    policy = ActorPolicy(OBS_SHAPE, N_UVS, ACTION_DIMS, make_algo_config("drl-disastervc"))
    return {name: tensor.numpy().copy() for name, tensor in policy.model.state_dict().items()}


def hostile_weights(good: dict[str, np.ndarray], seq: Seq) -> list[tuple[str, list]]:
    name = next(iter(good))
    nan = {**good, name: np.full_like(good[name], np.nan)}
    doubles = {**good, name: good[name].astype(np.float64)}
    wrong_shape = {**good, name: np.zeros((3, 3), dtype=np.float32)}

    def weights(arrays, meta) -> list:
        return [bytes(f) for f in encode("weights", arrays, meta, seq(), "learner/fake")]

    return [
        ("nonfinite", weights(nan, {"version": 50})),
        ("dtype", weights(doubles, {"version": 50})),
        ("meta", weights(good, {})),
        ("meta", weights(good, {"version": "latest"})),
        ("version", repacked(weights(good, {"version": 50}), v=3)),
        ("truncated", weights(good, {"version": 50})[:-1]),
        ("kind", [bytes(f) for f in encode("trajectory", trajectory_arrays(1.0), {"actor_id": 0, "episodes": []},
                                           seq(), "learner/fake")]),
        ("too_large", repacked(weights(good, {"version": 50}), meta={"version": 50, "pad": "x" * (2**20 + 1)})),
        ("header", [os.urandom(200)]),
        ("invalid", weights(wrong_shape, {"version": 50})),  # decodes, but does not fit the policy
    ]


def test_actor_rejects_hostile_weights_then_loads_good_ones(tmp_path: Path, context) -> None:
    addresses = endpoints()
    pub = make_socket(context, zmq.PUB, SocketConfig(send_hwm=1000), bind=addresses["weights"])
    sink = make_socket(context, zmq.PULL, SocketConfig(recv_hwm=1000), bind=addresses["trajectories"])
    actor = Service(tmp_path, "actor", addresses, "--actor-id", "0", "--envs", "1")
    seq = Seq()
    good = policy_weights()
    attack = hostile_weights(good, seq)
    expected = Counter(reason for reason, _ in attack)

    def publish_until(predicate, messages, timeout_s: float, what: str) -> Samples:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for frames in messages():
                send_message(pub, frames, zmq.NOBLOCK)
            while recv_message(sink, 0) is not None:
                pass
            text = scrape_text("127.0.0.1", actor.metrics_port)
            if text and predicate(parse_samples(text)):
                return parse_samples(text)
            time.sleep(0.2)
        raise AssertionError(f"timed out waiting for {what}")

    def version(samples: Samples) -> float:
        return total(samples, "dvc_actor_weight_version")

    try:
        # the actor is waiting for its first weights: a stream of garbage must not get in
        samples = publish_until(lambda s: all(rejected(s)[r] >= n for r, n in expected.items()),
                                lambda: [frames for _, frames in attack], 60, "every rejection reason")
        assert version(samples) == 0 and actor.process.poll() is None
        samples = publish_until(lambda s: version(s) == 7, lambda: [
            [bytes(f) for f in encode("weights", good, {"version": 7}, seq(), "learner/fake")]], 30, "version 7")
        # garbage after good weights leaves the good ones in place, and the actor acts with them
        before = sum(rejected(samples).values())
        samples = publish_until(lambda s: sum(rejected(s).values()) >= before + 2, lambda: [
            attack[0][1], hostile_weights(good, seq)[-1][1]], 30, "more rejections")
        assert version(samples) == 7 and total(samples, "dvc_trajectory_batches_sent_total") > 0
        frames = recv_message(sink, 10_000)
        assert frames is not None
        assert set(decode(frames, trajectory_schema(OBS_SHAPE, N_ACTION_COMPONENTS)).arrays["weight_version"]) == {7}
        # weights over twice the policy's size are refused whole (and the good ones stay in place)
        before = rejected(samples)["too_large"]
        huge = {**good, "padding": np.zeros(16 * 2**20, dtype=np.float32)}
        samples = publish_until(lambda s: rejected(s)["too_large"] > before, lambda: [
            [bytes(f) for f in encode("weights", huge, {"version": 9}, seq(), "learner/fake")]], 30, "a too_large")
        assert version(samples) == 7
        assert actor.stop() == 0
    finally:
        pub.close(linger=0)
        sink.close(linger=0)
        actor.kill()
