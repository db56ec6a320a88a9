"""CURVE on the cluster's sockets, for real: key files, the allow-list, a real replay and a real
learner process refusing unknown clients, a byte-recording TCP relay that must see no plaintext,
and tampered bytes that must not get through."""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq
from click.testing import CliRunner
from wire_helpers import TINY_ACTION_COMPONENTS as N_ACTION_COMPONENTS
from wire_helpers import TINY_OBS_SHAPE as OBS_SHAPE
from wire_helpers import TINY_UNROLL_LENGTH, Sockets, trajectory_arrays

from disastervc.common.cluster.config import ClusterConfig
from disastervc.common.config.loader import ConfigError
from disastervc.common.telemetry.metrics import MetricsRegistry
from disastervc.common.training.config import TrainConfig
from disastervc.common.training.run_spec import ResolvedRun
from disastervc.common.wire.protocol import ProtocolError, Signer, decode, encode
from disastervc.common.wire.schemas import batch_schema, weights_schema
from disastervc.common.wire.security import (
    AllowList,
    CurveKeys,
    CurveKeysError,
    endpoint_is_loopback,
    generate_keys,
    needs_curve,
    read_signing_key,
    start_authenticator,
    stop_authenticator,
    write_signing_key,
)
from disastervc.common.wire.sockets import SocketConfig, bound_endpoint, recv_message, send_message
from disastervc.services.actor.service import ActorService
from disastervc.services.coordinator.cli import main as cluster_main
from disastervc.services.coordinator.cluster import free_port, with_weights_key
from disastervc.services.coordinator.scrape import parse_samples, scrape_text, total
from disastervc.services.learner.service import LearnerService
from disastervc.services.replay.cli import main as replay_main
from disastervc.services.replay.service import ReplayService

MARKER = "PLAINTEXT-MARKER-5d41402abc4b2a76"
PATTERN = np.array([1234.5678, -8765.4321, 3.1415927, 2.7182817], dtype=np.float32)


def marked_trajectory(seq: int) -> list:
    """A trajectory whose header carries MARKER and whose rewards repeat PATTERN."""
    arrays = trajectory_arrays(steps=4)
    arrays["rewards"] = np.tile(PATTERN, 1).reshape(4, 1)
    return encode("trajectory", arrays, {"actor_id": 0, "episodes": [{"note": MARKER}]}, seq, f"actor/{MARKER}")


@pytest.fixture
def keys_dir(tmp_path: Path) -> Path:
    generate_keys(tmp_path / "keys")
    return tmp_path / "keys"


def loopback_cluster(**values) -> ClusterConfig:
    endpoints = {name: f"tcp://127.0.0.1:{free_port()}" for name in ("trajectories", "batches", "weights")}
    return ClusterConfig(**{**endpoints, **values})


class ReplayThread:
    """A real ReplayService serving in a thread until ``stop``."""

    def __init__(self, cluster: ClusterConfig, capacity: int = 4) -> None:
        self.cluster = cluster
        self.metrics = MetricsRegistry("replay", process_metrics=False)
        self.service = ReplayService(cluster, capacity, 1, OBS_SHAPE, N_ACTION_COMPONENTS, self.metrics)
        self.stop_event = threading.Event()
        self.thread = threading.Thread(target=self.service.run, args=(self.stop_event,), daemon=True)
        self.thread.start()

    def received(self) -> float:
        return self.metrics.registry.get_sample_value("dvc_trajectory_batches_received_total") or 0.0

    def wait_received(self, count: int, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.received() >= count:
                return True
            time.sleep(0.05)
        return False

    def stop(self) -> None:
        self.stop_event.set()
        self.thread.join(timeout=10)
        assert not self.thread.is_alive()


class TcpRelay:
    """A man in the middle: forwards bytes between clients and ``target_port``, records both
    directions, and may flip the byte at ``flip_at`` of the first connection's client -> server stream."""

    def __init__(self, target_port: int, flip_at: int | None = None) -> None:
        self.target_port = target_port
        self.flip_at = flip_at
        self.flipped = False
        self.recorded = bytearray()
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self._peers: dict[socket.socket, socket.socket] = {}
        self._upstream_sent: dict[socket.socket, int] = {}
        self._connections = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            readable, _, _ = select.select([self.listener, *self._peers], [], [], 0.05)
            for sock in readable:
                if sock is self.listener:
                    self._accept()
                elif sock in self._peers:
                    self._forward(sock)
        for sock in [self.listener, *self._peers]:
            sock.close()

    def _accept(self) -> None:
        client, _ = self.listener.accept()
        upstream = socket.create_connection(("127.0.0.1", self.target_port))
        self._peers[client], self._peers[upstream] = upstream, client
        if self._connections == 0:
            self._upstream_sent[client] = 0  # only the first connection may be tampered with
        self._connections += 1

    def _forward(self, sock: socket.socket) -> None:
        try:
            data = bytearray(sock.recv(65536))
        except OSError:
            data = bytearray()
        other = self._peers[sock]
        if not data:
            for end in (sock, other):
                self._peers.pop(end, None)
                end.close()
            return
        self.recorded += data
        if sock in self._upstream_sent and self.flip_at is not None and not self.flipped:
            offset = self.flip_at - self._upstream_sent[sock]
            if 0 <= offset < len(data):
                data[offset] ^= 0x20
                self.flipped = True
            self._upstream_sent[sock] += len(data)
        with contextlib.suppress(OSError):  # the other end is gone: its close is seen on the next select
            other.sendall(data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def port_of(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


# -- when CURVE is on --------------------------------------------------------------------------------
@pytest.mark.parametrize("address, loopback", [
    ("tcp://127.0.0.1:5555", True), ("tcp://127.3.2.1:5555", True), ("tcp://localhost:5555", True),
    ("tcp://[::1]:5555", True), ("ipc:///tmp/dvc.sock", True), ("inproc://weights", True),
    ("tcp://10.0.0.7:5555", False), ("tcp://*:5555", False), ("tcp://0.0.0.0:5555", False),
    ("tcp://replay.example.org:5555", False), ("tcp://eth0:5555", False), ("tcp://[2001:db8::1]:5555", False),
    ("tcp://10.0.0.7:0;127.0.0.1:5555", False), ("ws://127.0.0.1:5555", False), ("127.0.0.1:5555", False),
])
def test_endpoint_is_loopback(address: str, loopback: bool) -> None:
    assert endpoint_is_loopback(address) is loopback


def test_curve_settings_are_validated_naming_the_field(tmp_path: Path, keys_dir: Path) -> None:
    assert not needs_curve(ClusterConfig())  # loopback, "auto": off, as test_cluster.py relies on
    assert needs_curve(ClusterConfig(curve="on", keys_dir=str(keys_dir)))
    remote = {"weights": "tcp://192.0.2.10:5557"}
    with pytest.raises(ValueError, match=r"cluster\.keys_dir is not set.*dvc-cluster keys DIR"):
        ClusterConfig(**remote)
    assert needs_curve(ClusterConfig(**remote, keys_dir=str(keys_dir)))
    with pytest.raises(ValueError, match=r"cluster\.curve = \"off\".*cluster\.weights.*insecure_allow_plaintext"):
        ClusterConfig(**remote, curve="off")
    assert not needs_curve(ClusterConfig(**remote, curve="off", insecure_allow_plaintext=True))
    missing = tmp_path / "nowhere"
    with pytest.raises(ValueError, match=f"keys_dir = {missing} is not a folder.*dvc-cluster keys {missing}"):
        ClusterConfig(curve="on", keys_dir=str(missing))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match=f"{empty / 'server.key'} is missing.*dvc-cluster keys {empty}"):
        ClusterConfig(curve="on", keys_dir=str(empty))
    with pytest.raises(ConfigError, match="curve"):
        ClusterConfig.from_dict({"curve": "sometimes"})
    with pytest.raises(ValueError, match="cluster.curve must be one of"):
        ClusterConfig(curve="sometimes")


# -- key files ---------------------------------------------------------------------------------------
def test_keys_command_writes_private_secrets_and_refuses_to_overwrite(tmp_path: Path) -> None:
    target = tmp_path / "keys"
    runner = CliRunner()
    result = runner.invoke(cluster_main, ["keys", str(target)])
    assert result.exit_code == 0, result.output
    for name in ("server", "actor", "learner"):
        assert (target / f"{name}.key").stat().st_mode & 0o777 == 0o644
        assert (target / f"{name}.key_secret").stat().st_mode & 0o777 == 0o600
    allowed = sorted(p.name for p in (target / "authorized_clients").iterdir())
    assert allowed == ["actor.key", "learner.key"]  # never the server's, never a secret
    assert (target / "authorized_clients" / "actor.key").read_bytes() == (target / "actor.key").read_bytes()
    assert not [p for p in target.iterdir() if p.name.startswith(".keys-")]
    before = (target / "server.key_secret").read_bytes()
    again = runner.invoke(cluster_main, ["keys", str(target)])
    assert again.exit_code == 1 and "refusing to overwrite" in again.output and "--force" in again.output
    assert (target / "server.key_secret").read_bytes() == before
    forced = runner.invoke(cluster_main, ["keys", str(target), "--force"])
    assert forced.exit_code == 0 and (target / "server.key_secret").read_bytes() != before
    keys = CurveKeys.load(target, server=True, client="learner")
    assert keys.server_secret and keys.client_secret and keys.server_secret.decode() not in repr(keys)


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o660])
def test_a_group_or_world_readable_secret_is_refused_naming_the_file(keys_dir: Path, mode: int) -> None:
    secret = keys_dir / "server.key_secret"
    secret.chmod(mode)
    with pytest.raises(CurveKeysError, match=f"{secret} is accessible by group or others.*chmod 600"):
        CurveKeys.load(keys_dir, server=True)
    CurveKeys.load(keys_dir, client="actor")  # an actor never reads the server's secret


def test_missing_or_malformed_key_files_are_named(keys_dir: Path) -> None:
    (keys_dir / "actor.key_secret").unlink()
    with pytest.raises(CurveKeysError, match=f"missing CURVE secret key file {keys_dir / 'actor.key_secret'}"):
        CurveKeys.load(keys_dir, client="actor")
    (keys_dir / "learner.key").write_text("curve\n    nothing here\n")
    with pytest.raises(CurveKeysError, match=f"bad CURVE key file {keys_dir / 'learner.key'}"):
        CurveKeys.load(keys_dir, client="learner")
    for allowed in (keys_dir / "authorized_clients").iterdir():
        allowed.unlink()
    with pytest.raises(CurveKeysError, match="holds no client"):
        CurveKeys.load(keys_dir, server=True)
    with pytest.raises(CurveKeysError, match="does not exist.*dvc-cluster keys"):
        CurveKeys.load(keys_dir / "absent", client="actor")


def test_services_fail_fast_without_keys(tmp_path: Path) -> None:
    config = tmp_path / "cluster.toml"
    config.write_text('[train]\nscene = "tiny"\n[cluster]\ncurve = "on"\n')
    result = CliRunner().invoke(replay_main, ["--config", str(config)])
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit)
    assert "cluster.keys_dir is not set" in result.output and "dvc-cluster keys DIR" in result.output
    up = CliRunner().invoke(cluster_main, ["up", "--config", str(config), "--fixed-endpoints", "--quiet",
                                           "--run-dir", str(tmp_path / "run")])
    assert up.exit_code == 1 and "dvc-cluster keys DIR" in up.output
    assert not (tmp_path / "run").exists()  # nothing was started
    process = subprocess.run([sys.executable, "-m", "disastervc.services.actor", "--config", str(config)],
                             capture_output=True, text=True, timeout=60)
    assert process.returncode == 1 and "dvc-cluster keys DIR" in process.stderr
    assert "Traceback" not in process.stderr


def test_the_authenticator_is_shared_per_context(keys_dir: Path, sockets: Sockets) -> None:
    keys = CurveKeys.load(keys_dir, server=True)
    first = start_authenticator(sockets.context, keys)
    assert start_authenticator(sockets.context, keys) is first
    stop_authenticator(first)
    assert first.is_alive()
    stop_authenticator(first)
    assert not first.is_alive()
    with pytest.raises(ValueError, match="not both"):
        sockets.make(zmq.PAIR, bind="inproc://a", connect="inproc://a", security=keys)
    with pytest.raises(CurveKeysError, match="without a client pair"):
        sockets.make(zmq.PUSH, connect="tcp://127.0.0.1:9", security=keys)


# -- who may talk ------------------------------------------------------------------------------------
def test_replay_takes_trajectories_only_from_allow_listed_keys(tmp_path: Path, keys_dir: Path,
                                                               sockets: Sockets,
                                                               caplog: pytest.LogCaptureFixture) -> None:
    generate_keys(tmp_path / "other")
    actor = CurveKeys.load(keys_dir, client="actor")
    stranger = CurveKeys.load(tmp_path / "other", client="actor")
    unknown_key = CurveKeys(keys_dir, actor.server_public, None, stranger.client_public, stranger.client_secret)
    wrong_server = CurveKeys(keys_dir, stranger.server_public, None, actor.client_public, actor.client_secret)
    replay = ReplayThread(loopback_cluster(curve="on", keys_dir=str(keys_dir)))
    endpoint = replay.cluster.trajectories
    config = SocketConfig(send_timeout_ms=200)
    try:
        for seq, security in enumerate((None, unknown_key, wrong_server), start=1):
            push = sockets.make(zmq.PUSH, config, connect=endpoint, security=security)
            send_message(push, encode("trajectory", trajectory_arrays(1.0), {"actor_id": 9, "episodes": []},
                                      seq, "intruder"))
        assert not replay.wait_received(1, timeout_s=2.0)
        refusals = [r.getMessage() for r in caplog.records if "refused a CURVE client" in r.getMessage()]
        stranger_key = stranger.client_public.decode()
        # the stranger's key, named once however often it retried; the wrong-server client never got as far
        assert len(refusals) == 1 and stranger_key in refusals[0] and "authorized_clients" in refusals[0]
        assert all(r.levelno == logging.WARNING for r in caplog.records if "refused" in r.getMessage())
        push = sockets.make(zmq.PUSH, config, connect=endpoint, security=actor)
        assert send_message(push, encode("trajectory", trajectory_arrays(2.0), {"actor_id": 0, "episodes": []},
                                         1, "actor0"))
        assert replay.wait_received(1, timeout_s=10.0)
        time.sleep(0.3)
        assert replay.received() == 1
    finally:
        replay.stop()


def test_learner_weights_and_batches_flow_only_between_allow_listed_keys(tmp_path: Path, keys_dir: Path,
                                                                          sockets: Sockets) -> None:
    """A real dvc-learner process with CURVE: an authorised SUB gets its weights, a SUB without keys
    or with an unknown key gets nothing; its DEALER (learner keys) gets a batch from the replay."""
    generate_keys(tmp_path / "other")
    replay = ReplayThread(loopback_cluster(curve="on", keys_dir=str(keys_dir)))
    cluster = replay.cluster
    actor = CurveKeys.load(keys_dir, client="actor")
    # held before the learner asks: a request the learner abandons when it re-opens its DEALER after
    # 3 s without batches would otherwise take it (see the report on stale requests)
    push = sockets.make(zmq.PUSH, connect=cluster.trajectories, security=actor)
    send_message(push, encode("trajectory", trajectory_arrays(1.0, steps=TINY_UNROLL_LENGTH, sequences=2),
                              {"actor_id": 0, "episodes": []}, 1, "actor0"))
    assert replay.wait_received(1, timeout_s=10.0)
    config_file = tmp_path / "learner.toml"
    config_file.write_text(f'[train]\nscene = "tiny"\nrun_dir = "{tmp_path / "run"}"\n'
                           f'[cluster]\ncurve = "on"\nkeys_dir = "{keys_dir}"\nrepublish_interval_s = 0.3\n')
    metrics_port = free_port()
    learner = subprocess.Popen(
        [sys.executable, "-m", "disastervc.services.learner", "--config", str(config_file),
         f"--trajectories={cluster.trajectories}", f"--batches={cluster.batches}", f"--weights={cluster.weights}",
         "--metrics-port", str(metrics_port)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    stranger = CurveKeys.load(tmp_path / "other", client="actor")
    unknown_key = CurveKeys(keys_dir, actor.server_public, None, stranger.client_public, stranger.client_secret)
    subscribers = {name: sockets.make(zmq.SUB, connect=cluster.weights, security=keys)
                   for name, keys in (("authorised", actor), ("no keys", None), ("unknown key", unknown_key))}
    try:
        frames = recv_message(subscribers["authorised"], 90_000)
        assert frames is not None, "the authorised subscriber got no weights"
        assert decode(frames, weights_schema()).meta["version"] >= 1
        for name in ("no keys", "unknown key"):  # six republish intervals later: still nothing
            assert recv_message(subscribers[name], 2000) is None, name
        def learner_metric(name: str) -> float:
            return total(parse_samples(scrape_text("127.0.0.1", metrics_port) or ""), name)

        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and learner_metric("dvc_learner_updates_total") < 1:
            time.sleep(0.3)
        assert learner_metric("dvc_learner_updates_total") == 1  # the batch came over the CURVE DEALER
        assert learner_metric("dvc_learner_batches_received_total") == 1
    finally:
        learner.terminate()
        _, stderr = learner.communicate(timeout=30)
        replay.stop()
    assert learner.returncode == 0, stderr.decode()[-2000:]


# -- what a listener on the path sees, and what it can change ----------------------------------------
@pytest.mark.parametrize("curve", ["on", "off"])
def test_a_listener_on_the_path_sees_no_plaintext_under_curve(curve: str, keys_dir: Path,
                                                              sockets: Sockets) -> None:
    replay = ReplayThread(loopback_cluster(curve=curve, keys_dir=str(keys_dir)))
    relay = TcpRelay(port_of(replay.cluster.trajectories))
    security = CurveKeys.load(keys_dir, client="actor") if curve == "on" else None
    try:
        push = sockets.make(zmq.PUSH, connect=f"tcp://127.0.0.1:{relay.port}",
                           security=security)
        assert send_message(push, marked_trajectory(1))
        assert replay.wait_received(1, timeout_s=10.0)  # it did pass through the relay
    finally:
        relay.close()
        replay.stop()
    recorded = bytes(relay.recorded)
    assert len(recorded) > PATTERN.nbytes * 100
    visible = MARKER.encode() in recorded or PATTERN.tobytes() in recorded
    assert visible is (curve == "off")


def test_a_byte_flipped_in_a_curve_stream_drops_the_message(keys_dir: Path, sockets: Sockets) -> None:
    replay = ReplayThread(loopback_cluster(curve="on", keys_dir=str(keys_dir)))
    relay = TcpRelay(port_of(replay.cluster.trajectories), flip_at=6000)  # inside the obs frame's ciphertext
    dealer = sockets.make(zmq.DEALER, connect=replay.cluster.batches,
                         security=CurveKeys.load(keys_dir, client="learner"))
    try:
        push = sockets.make(zmq.PUSH, connect=f"tcp://127.0.0.1:{relay.port}",
                           security=CurveKeys.load(keys_dir, client="actor"))
        assert send_message(push, encode("trajectory", trajectory_arrays(7.0), {"actor_id": 7, "episodes": []},
                                         1, "actor7"))
        assert not replay.wait_received(1, timeout_s=2.0) and relay.flipped
        # the connection was dropped and re-made: the next message gets through, the altered one never did
        assert send_message(push, encode("trajectory", trajectory_arrays(8.0), {"actor_id": 8, "episodes": []},
                                         2, "actor7"))
        assert replay.wait_received(1, timeout_s=10.0)
        send_message(dealer, encode("batch_request", {}, {"batch_size": 1}, 1, "learner"))
        frames = recv_message(dealer, 5000)
        assert frames is not None
        served = decode(frames, batch_schema(OBS_SHAPE, N_ACTION_COMPONENTS))
        assert served.meta["actor_id"] == 8 and np.all(served.arrays["rewards"] == 8.0)
        assert recv_message(dealer, 300) is None and replay.received() == 1
    finally:
        relay.close()
        replay.stop()


def test_a_byte_flipped_in_a_signed_plaintext_message_fails_the_signature(sockets: Sockets) -> None:
    signer = Signer(os.urandom(32))
    pull = sockets.make(zmq.PULL, bind="tcp://127.0.0.1:*")
    port = port_of(pull.getsockopt(zmq.LAST_ENDPOINT).decode())
    relay = TcpRelay(port, flip_at=6000)
    push = sockets.make(zmq.PUSH, connect=f"tcp://127.0.0.1:{relay.port}")
    try:
        assert send_message(push, encode("trajectory", trajectory_arrays(3.0), {"actor_id": 0, "episodes": []},
                                         1, "actor0", signer=signer))
        frames = recv_message(pull, 5000)
        assert frames is not None and relay.flipped  # NULL mechanism: the altered message arrives...
        with pytest.raises(ProtocolError) as caught:
            decode(frames, signer=signer)
        assert caught.value.reason == "signature"  # ...and the HMAC catches it
        assert send_message(push, encode("trajectory", trajectory_arrays(3.0), {"actor_id": 0, "episodes": []},
                                         2, "actor0", signer=signer))
        assert decode(recv_message(pull, 5000), signer=signer).seq == 2  # an unaltered one verifies
    finally:
        relay.close()


# -- roles: each server socket admits only the keys of the roles that talk to it --------------------
def test_each_server_socket_admits_only_its_roles_keys(keys_dir: Path, sockets: Sockets) -> None:
    """An actor's key pushes trajectories but gets no batch (the learner's role); the learner's key gets
    batches but pushes no trajectory."""
    replay = ReplayThread(loopback_cluster(curve="on", keys_dir=str(keys_dir)))
    actor, learner = CurveKeys.load(keys_dir, client="actor"), CurveKeys.load(keys_dir, client="learner")
    config = SocketConfig(send_timeout_ms=200)
    try:
        as_learner = sockets.make(zmq.PUSH, config, connect=replay.cluster.trajectories, security=learner)
        send_message(as_learner, encode("trajectory", trajectory_arrays(1.0), {"actor_id": 0, "episodes": []},
                                        1, "learner-pretending"))
        as_actor = sockets.make(zmq.PUSH, config, connect=replay.cluster.trajectories, security=actor)
        assert send_message(as_actor, encode("trajectory", trajectory_arrays(2.0), {"actor_id": 0, "episodes": []},
                                             2, "actor0"))
        assert replay.wait_received(1, timeout_s=10.0)
        thief = sockets.make(zmq.DEALER, config, connect=replay.cluster.batches, security=actor)
        send_message(thief, encode("batch_request", {}, {"batch_size": 1}, 3, "actor-pretending"))
        assert recv_message(thief, 2000) is None  # its handshake was refused: the request never arrived
        assert not replay.service.waiting
        rightful = sockets.make(zmq.DEALER, config, connect=replay.cluster.batches, security=learner)
        send_message(rightful, encode("batch_request", {}, {"batch_size": 1}, 4, "learner"))
        served = decode(recv_message(rightful, 10_000), batch_schema(OBS_SHAPE, N_ACTION_COMPONENTS))
        assert np.all(served.arrays["rewards"] == 2.0)  # the actor's trajectory, the learner's was refused
        assert replay.received() == 1
    finally:
        replay.stop()


def test_the_allow_list_follows_its_folder_and_refuses_an_unsafe_one(keys_dir: Path) -> None:
    allow_list = AllowList(keys_dir / "authorized_clients")
    actor = CurveKeys.load(keys_dir, client="actor").client_public
    assert allow_list.callback("trajectories", actor) and allow_list.callback("weights", actor)
    assert not allow_list.callback("batches", actor)
    (keys_dir / "authorized_clients" / "actor.key").unlink()  # revoked: its next connection is refused
    assert not allow_list.callback("trajectories", actor)
    os.chmod(keys_dir / "authorized_clients", 0o777)
    with pytest.raises(CurveKeysError, match="writable by group or others.*chmod go-w"):
        CurveKeys.load(keys_dir, server=True)


# -- signed weights: an actor loads only weights signed with the run's key ------------------------------
def test_weights_signing_keys_are_private_files(tmp_path: Path) -> None:
    path = write_signing_key(tmp_path / "run" / "weights.key")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and len(path.read_bytes()) == 32
    key = path.read_bytes()
    assert write_signing_key(path) == path and path.read_bytes() == key  # kept: a resumed run signs alike
    assert read_signing_key(path).verify([b"x"], Signer(key).sign([b"x"]))
    path.chmod(0o640)
    with pytest.raises(CurveKeysError, match="accessible by group or others.*chmod 600"):
        read_signing_key(path)
    short = tmp_path / "short.key"
    short.write_bytes(b"tiny")
    short.chmod(0o600)
    with pytest.raises(CurveKeysError, match="at least 16 bytes"):
        read_signing_key(short)
    with pytest.raises(CurveKeysError, match="missing weights signing key file"):
        read_signing_key(tmp_path / "absent.key")


def test_a_one_host_run_signs_its_weights_with_a_key_of_its_own(tmp_path: Path) -> None:
    signed = with_weights_key(loopback_cluster(), tmp_path / "run")
    assert signed.weights_key_file == str(tmp_path / "run" / "weights.key")
    assert stat.S_IMODE(Path(signed.weights_key_file).stat().st_mode) == 0o600
    configured = loopback_cluster(weights_key_file=str(tmp_path / "mine.key"))
    assert with_weights_key(configured, tmp_path / "run") is configured


def test_an_actor_with_a_signing_key_loads_only_weights_that_verify(tmp_path: Path, sockets: Sockets) -> None:
    key_file = write_signing_key(tmp_path / "weights.key")
    cluster = loopback_cluster(weights_key_file=str(key_file))
    pub = sockets.make(zmq.PUB, SocketConfig(send_hwm=100), bind=cluster.weights)
    metrics = MetricsRegistry("actor", process_metrics=False)
    actor = ActorService(0, ResolvedRun.resolve(TrainConfig(scene="tiny")), cluster, metrics, n_envs=1)
    good = {name: tensor.numpy().copy() for name, tensor in actor.policy.model.state_dict().items()}
    forger = Signer(os.urandom(32))
    try:
        attempts = [("signature", encode("weights", good, {"version": 5}, 1, "learner/forged")),
                    ("signature", encode("weights", good, {"version": 6}, 2, "learner/forged", signer=forger))]
        for reason, frames in attempts:
            for _ in range(100):  # bounded: the subscription may still be on its way (slow joiner)
                send_message(pub, frames, zmq.NOBLOCK)
                assert not actor._take_weights(timeout_ms=100)
                if metrics.registry.get_sample_value("dvc_messages_rejected_total", {"reason": reason}):
                    break
        assert metrics.registry.get_sample_value("dvc_messages_rejected_total", {"reason": "signature"}) >= 2
        assert actor.policy.version == 0
        signed = encode("weights", good, {"version": 7}, 3, "learner/real", signer=read_signing_key(key_file))
        for _ in range(100):
            send_message(pub, signed, zmq.NOBLOCK)
            if actor._take_weights(timeout_ms=100):
                break
        assert actor.policy.version == 7
    finally:
        actor.sub.close(linger=0)
        actor.push.close(linger=0)


def test_a_learner_with_a_signing_key_signs_every_weights_message(tmp_path: Path, sockets: Sockets) -> None:
    key_file = write_signing_key(tmp_path / "weights.key")
    cluster = loopback_cluster(weights_key_file=str(key_file))
    learner = LearnerService(ResolvedRun.resolve(TrainConfig(scene="tiny", run_dir=str(tmp_path / "run"))), cluster,
                             MetricsRegistry("learner", process_metrics=False))
    sub = sockets.make(zmq.SUB, connect=cluster.weights)
    try:
        frames = None
        for _ in range(100):  # bounded: until the subscription has reached the publisher
            learner._publish(*learner.latest)
            frames = recv_message(sub, 100)
            if frames is not None:
                break
        assert frames is not None
        assert decode(frames, weights_schema(), signer=read_signing_key(key_file)).meta["version"] == 1
        with pytest.raises(ProtocolError) as caught:
            decode(frames, weights_schema(), signer=Signer(os.urandom(32)))
        assert caught.value.reason == "signature"
    finally:
        learner.pub.close(linger=0)


def test_recv_message_waits_for_the_whole_of_a_large_curve_message(keys_dir: Path) -> None:
    """Under CURVE, poll reports a socket readable when a large message starts to arrive, before the whole
    message can be received; recv_message must keep waiting until its timeout, not answer None then (it
    did, 7 ms into a 10 s wait, for every 3.2 MB batch; the transport bench's receiver read that as a
    stalled sender)."""
    server_keys = CurveKeys.load(keys_dir, server=True)
    batch = [b"header", np.zeros(3_200_000, np.uint8)]  # one sequence of city-earthquake, as in the bench
    for _ in range(3):
        sockets, client = Sockets(), Sockets()
        authenticator = start_authenticator(sockets.context, server_keys)
        try:
            pull = sockets.make(zmq.PULL, bind="tcp://127.0.0.1:*", security=server_keys, role="trajectories")
            push = client.make(zmq.PUSH, connect=bound_endpoint(pull),
                               security=CurveKeys.load(keys_dir, client="actor"))
            sender = threading.Timer(0.3, send_message, args=(push, batch))
            sender.start()
            started = time.monotonic()
            frames = recv_message(pull, timeout_ms=10_000)
            sender.join()
            assert frames is not None, f"None after {time.monotonic() - started:.3f} s of a 10 s wait"
            assert bytes(frames[0]) == b"header" and len(frames[1]) == 3_200_000
        finally:
            client.close()
            pull.close(linger=0)
            stop_authenticator(authenticator)  # before the context ends: the ZAP handler has a socket in it
            sockets.close()
