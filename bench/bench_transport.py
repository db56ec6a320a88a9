"""Transport benchmark: the DisasterVC wire protocol against bare pyzmq, between real processes.

1. Throughput of a trajectory batch PUSH -> PULL over tcp loopback between two spawned
   processes: the protocol path (encode, send_message copy=False, recv_message, full schema
   validation in decode, NaN checks included) against a bare pyzmq send_multipart /
   recv_multipart of the same bytes. Two sizes: 10 sequences of city-earthquake (obs
   (16, 10, 2, 10, 50, 50) float32, 32 MB) and 1 sequence (3.2 MB). Target: protocol >= 0.8 x bare.
2. The same batches actor -> replay -> learner: a protocol sender PUSHes to a real replay process
   (``python -m disastervc.services.replay``, b_K = 1 so each batch is served once) and a learner-like
   DEALER asks for them with the learner's credit of 2 and decodes every reply, against a bare pyzmq
   chain of the same shape (PUSH -> a PULL/PUSH forwarding process -> PULL) moving the same bytes.
3. Latency of the full model's weights (MHRA and PC, as the learner publishes them) PUB -> 2 SUB
   processes (one per actor of the main job), from publish to decoded (p50, p99).
4. The cost of CURVE (what a cluster across hosts runs, ``[cluster] curve``): case 1's protocol path
   with the PULL a CURVE server (its ZAP authenticator running, as the replay's) and the PUSH a CURVE
   client with the actor's keys, against the same path in plaintext, both sizes, in the same
   alternation. Reported as the ratio of encrypted to plaintext throughput (no target: a figure to know).

Run: ``.venv/bin/python bench/bench_transport.py [--quick]``; writes bench/results_transport.json.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from disastervc.common.algos.config import make_algo_config
from disastervc.common.models.network import build_model
from disastervc.common.wire.protocol import decode, encode
from disastervc.common.wire.schemas import batch_schema, trajectory_schema, weights_schema
from disastervc.common.wire.security import CurveKeys, generate_keys, start_authenticator, stop_authenticator
from disastervc.common.wire.sockets import SocketConfig, bound_endpoint, make_socket, recv_message, send_message
from disastervc.services.coordinator.cluster import free_port

OBS_SHAPE = (2, 10, 50, 50)  # city-earthquake: (channel, z, x, y) of 20 m cubes
T_STEPS = 15
N_ACTION_DIMS = 6  # 2 UVs x (polar, azimuth, distance)
TARGET_RATIO = 0.8
RESULTS_PATH = Path(__file__).with_name("results_transport.json")
CONFIG = SocketConfig(send_hwm=4, recv_hwm=4, recv_timeout_ms=10_000, send_timeout_ms=10_000)


def trajectory_arrays(n_sequences: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(n_sequences)
    T, B = T_STEPS, n_sequences
    return {"obs": rng.random((T + 1, B, *OBS_SHAPE), dtype=np.float32),
            "actions": rng.integers(0, 5, (T, B, N_ACTION_DIMS)),
            "rewards": rng.standard_normal((T, B)).astype(np.float32),
            "behaviour_logp": -rng.random((T, B), dtype=np.float32),
            "dones": np.zeros((T, B), bool), "weight_version": np.zeros(B, np.int64)}


def weight_arrays() -> dict[str, np.ndarray]:
    """The full model's state (MHRA and PC, the default config) as the learner publishes it."""
    model = build_model(OBS_SHAPE, N_ACTION_DIMS // 3, (5, 8, 5), make_algo_config("drl-disastervc"))
    return {name: tensor.detach().numpy().copy() for name, tensor in model.state_dict().items()}


# --- throughput -----------------------------------------------------------------------------------

def _bare_socket(ctx: zmq.Context, zmq_type: int) -> zmq.Socket:
    """Plain pyzmq, with only the same queue bounds so both paths buffer alike."""
    sock = ctx.socket(zmq_type)
    sock.setsockopt(zmq.SNDHWM, CONFIG.send_hwm)
    sock.setsockopt(zmq.RCVHWM, CONFIG.recv_hwm)
    return sock


def _receiver(mode: str, n_sequences: int, n_messages: int, ports: Any, results: Any,
              keys_dir: str | None = None) -> None:
    ctx = zmq.Context()
    authenticator = None
    schema = trajectory_schema(OBS_SHAPE, N_ACTION_DIMS)
    if mode == "curve":
        assert keys_dir is not None
        keys = CurveKeys.load(keys_dir, server=True)
        authenticator = start_authenticator(ctx, keys)
        sock = make_socket(ctx, zmq.PULL, CONFIG, bind="tcp://127.0.0.1:*", security=keys, role="trajectories")
    elif mode == "protocol":
        sock = make_socket(ctx, zmq.PULL, CONFIG, bind="tcp://127.0.0.1:*")
    else:
        sock = _bare_socket(ctx, zmq.PULL)
        sock.bind("tcp://127.0.0.1:*")
    ports.put(bound_endpoint(sock))

    def receive() -> list[Any]:
        if mode == "bare":
            return sock.recv_multipart(copy=False)
        frames = recv_message(sock, timeout_ms=30_000)
        assert frames is not None, "sender stalled"
        assert decode(frames, schema).arrays["obs"].shape[1] == n_sequences
        return frames

    results.put(_timed_receive(receive, n_messages))
    sock.close(linger=0)
    stop_authenticator(authenticator)
    ctx.term()


def _timed_receive(receive: Callable[[], list[Any]], n_messages: int) -> tuple[float, int]:
    """Call ``receive`` n_messages + 1 times; message 0 is the warm-up and the clock starts when it lands:
    (seconds, bytes) of the other n_messages."""
    start, total_bytes = time.perf_counter(), 0
    for index in range(n_messages + 1):
        frames = receive()
        if index == 0:
            start = time.perf_counter()
        else:
            total_bytes += sum(len(frame) for frame in frames)
    return time.perf_counter() - start, total_bytes


def _sender(mode: str, n_sequences: int, n_messages: int, endpoint: str, keys_dir: str | None = None) -> None:
    ctx = zmq.Context()
    arrays = trajectory_arrays(n_sequences)
    meta = {"actor_id": 0, "episodes": [{"zeta": 0.5, "sigma": 0.7, "kappa": 0.4, "xi": 0.9}]}
    if mode in ("protocol", "curve"):
        keys = CurveKeys.load(keys_dir, client="actor") if mode == "curve" and keys_dir is not None else None
        sock = make_socket(ctx, zmq.PUSH, CONFIG, connect=endpoint, security=keys)
        for seq in range(n_messages + 1):
            assert send_message(sock, encode("trajectory", arrays, meta, seq, "bench-actor"))
    else:
        sock = _bare_socket(ctx, zmq.PUSH)
        sock.connect(endpoint)
        frames = encode("trajectory", arrays, meta, 0, "bench-actor")  # the same bytes, encoded once
        for _ in range(n_messages + 1):
            sock.send_multipart(frames, copy=False)
    sock.close(linger=-1)  # flush everything before exiting
    ctx.term()


def measure_throughput(mode: str, n_sequences: int, n_messages: int, keys_dir: str | None = None
                       ) -> dict[str, float]:
    """One PUSH -> PULL run between two spawned processes; ``mode`` is "bare", "protocol" or "curve"
    (the protocol path encrypted, with keys from ``keys_dir``)."""
    if mode == "curve" and keys_dir is None:
        raise ValueError("mode 'curve' needs keys_dir (a folder made by generate_keys)")
    spawn = mp.get_context("spawn")
    ports, results = spawn.Queue(), spawn.Queue()
    receiver = spawn.Process(target=_receiver, args=(mode, n_sequences, n_messages, ports, results, keys_dir))
    receiver.start()
    sender = spawn.Process(target=_sender, args=(mode, n_sequences, n_messages, ports.get(timeout=60), keys_dir))
    sender.start()
    elapsed_s, total_bytes = results.get(timeout=300)
    sender.join(timeout=60)
    receiver.join(timeout=60)
    return {"messages_per_s": n_messages / elapsed_s, "mb_per_s": total_bytes / elapsed_s / 1e6,
            "message_mb": total_bytes / n_messages / 1e6}


# --- actor -> replay -> learner ----------------------------------------------------------------------

def _bare_relay(inbound: str, outbound: str) -> None:
    """The bare chain's middle: PULL -> PUSH, frames forwarded as they came (no copy, no decode)."""
    ctx = zmq.Context()
    pull, push = _bare_socket(ctx, zmq.PULL), _bare_socket(ctx, zmq.PUSH)
    pull.bind(inbound)
    push.bind(outbound)
    while True:
        frames = pull.recv_multipart(copy=False)
        if len(frames) == 1 and frames[0].bytes == b"stop":
            break
        push.send_multipart(frames, copy=False)
    pull.close(linger=0)
    push.close(linger=-1)
    ctx.term()


def _chain_learner(mode: str, endpoint: str, n_messages: int) -> tuple[float, int]:
    """Receive n_messages + 1 batches (the first is the warm-up): (seconds, bytes) after the first."""
    ctx = zmq.Context()
    if mode == "protocol":
        sock = make_socket(ctx, zmq.DEALER, CONFIG, connect=endpoint)
        schema = batch_schema(OBS_SHAPE, N_ACTION_DIMS)

        def ask(seq: int) -> None:
            send_message(sock, encode("batch_request", {}, {"batch_size": 150}, seq, "bench-learner"), zmq.NOBLOCK)
        for seq in range(2):  # the learner's batch_prefetch
            ask(seq)
    else:
        sock = _bare_socket(ctx, zmq.PULL)
        sock.connect(endpoint)
    asked = 2

    def receive() -> list[Any]:
        nonlocal asked
        if mode != "protocol":
            return sock.recv_multipart(copy=False)
        frames = recv_message(sock, timeout_ms=60_000, copy=False)
        assert frames is not None, "the replay stopped serving"
        ask(asked)  # keep the credit, as the learner does
        asked += 1
        decode(frames, schema)
        return frames

    timed = _timed_receive(receive, n_messages)
    sock.close(linger=0)
    ctx.term()
    return timed


def measure_via_replay(mode: str, n_sequences: int, n_messages: int) -> dict[str, float]:
    inbound, outbound = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    spawn = mp.get_context("spawn")
    if mode == "protocol":
        middle: Any = subprocess.Popen(
            [sys.executable, "-m", "disastervc.services.replay", "--algo", "impact", "--scene", "city-earthquake",
             "--trajectories", inbound, "--batches", outbound, "--bm", "8", "--bk", "1", "--metrics-port", "0"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    else:
        middle = spawn.Process(target=_bare_relay, args=(inbound, outbound))
        middle.start()
    sender = spawn.Process(target=_sender, args=(mode, n_sequences, n_messages, inbound))
    sender.start()
    try:
        elapsed_s, total_bytes = _chain_learner(mode, outbound, n_messages)
    finally:
        sender.join(timeout=60)
        if mode == "protocol":
            middle.terminate()
            middle.wait(timeout=60)
        else:
            ctx = zmq.Context()
            stop = _bare_socket(ctx, zmq.PUSH)
            stop.connect(inbound)
            stop.send(b"stop")
            stop.close(linger=-1)
            ctx.term()
            middle.join(timeout=60)
    return {"messages_per_s": n_messages / elapsed_s, "mb_per_s": total_bytes / elapsed_s / 1e6,
            "message_mb": total_bytes / n_messages / 1e6}


# --- weight broadcast latency ---------------------------------------------------------------------

def _subscriber(endpoint: str, ready: Any, results: Any) -> None:
    ctx = zmq.Context()
    sock = make_socket(ctx, zmq.SUB, CONFIG, connect=endpoint)
    schema = weights_schema()
    latencies_s: list[float] = []
    announced = False
    while True:
        frames = recv_message(sock, timeout_ms=30_000)
        assert frames is not None, "publisher went silent"
        message = decode(frames, schema)
        received_ns = time.monotonic_ns()  # CLOCK_MONOTONIC is shared by every process on the host
        if message.meta.get("stop"):
            break
        if message.meta["version"] < 0 and not announced:
            ready.put(True)
            announced = True
        elif message.meta["version"] >= 0:
            latencies_s.append((received_ns - message.meta["sent_ns"]) / 1e9)
    results.put(latencies_s)
    sock.close(linger=0)
    ctx.term()


def measure_broadcast_latency(n_subscribers: int, n_versions: int, interval_s: float) -> dict[str, float]:
    spawn = mp.get_context("spawn")
    ctx = zmq.Context()
    pub = make_socket(ctx, zmq.PUB, CONFIG, bind="tcp://127.0.0.1:*")
    ready, results = spawn.Queue(), spawn.Queue()
    subscribers = [spawn.Process(target=_subscriber, args=(bound_endpoint(pub), ready, results))
                   for _ in range(n_subscribers)]
    for process in subscribers:
        process.start()
    weights = weight_arrays()
    seq = 0
    heard = 0
    while heard < n_subscribers:  # slow joiners: probe until every subscriber has heard one
        seq += 1
        send_message(pub, encode("weights", weights, {"version": -1, "sent_ns": 0}, seq, "bench-learner"))
        while heard < n_subscribers and not ready.empty():
            ready.get()
            heard += 1
        time.sleep(0.05)
    time.sleep(0.2)  # let the probes drain
    for version in range(n_versions):
        seq += 1
        meta = {"version": version, "sent_ns": time.monotonic_ns()}
        send_message(pub, encode("weights", weights, meta, seq, "bench-learner"))
        time.sleep(interval_s)
    send_message(pub, encode("weights", {}, {"version": 0, "stop": True}, seq + 1, "bench-learner"))
    latencies_ms = sorted(1e3 * value for _ in subscribers for value in results.get(timeout=60))
    for process in subscribers:
        process.join(timeout=30)
    pub.close(linger=0)
    ctx.term()
    return {"message_mb": sum(a.nbytes for a in weights.values()) / 1e6, "deliveries": len(latencies_ms),
            "expected_deliveries": n_subscribers * n_versions,
            "p50_ms": float(np.percentile(latencies_ms, 50)), "p99_ms": float(np.percentile(latencies_ms, 99)),
            "max_ms": latencies_ms[-1]}


# --- report ---------------------------------------------------------------------------------------

def _summary_row(label: str, runs: dict[str, list[dict[str, float]]], n_messages: int, repeats: int
                 ) -> dict[str, Any]:
    """Medians of the repeats per mode, their ratio, and the ratio of the best runs."""
    row: dict[str, Any] = {"message": label, "n_messages": n_messages, "repeats": repeats}
    for mode, measured in runs.items():
        row[f"{mode}_mb_per_s"] = statistics.median(r["mb_per_s"] for r in measured)
        row[f"{mode}_messages_per_s"] = statistics.median(r["messages_per_s"] for r in measured)
        row[f"{mode}_runs_mb_per_s"] = [r["mb_per_s"] for r in measured]
        row["message_mb"] = measured[0]["message_mb"]
    row["ratio"] = row["protocol_mb_per_s"] / row["bare_mb_per_s"]
    # on a shared machine the best run is the one least disturbed by other processes
    row["ratio_of_best"] = max(row["protocol_runs_mb_per_s"]) / max(row["bare_runs_mb_per_s"])
    return row


def run(quick: bool) -> dict[str, Any]:
    repeats = 1 if quick else 5
    throughput = []
    cases = (("10 sequences", measure_throughput, 10, 10 if quick else 40),
             ("1 sequence", measure_throughput, 1, 40 if quick else 200),
             ("10 sequences via the replay", measure_via_replay, 10, 10 if quick else 40))
    for label, measure, n_sequences, n_messages in cases:
        runs: dict[str, list[dict[str, float]]] = {"protocol": [], "bare": []}
        for _ in range(repeats):  # alternate, so drift on a shared machine hits both alike
            for mode in ("bare", "protocol"):
                runs[mode].append(measure(mode, n_sequences, n_messages))
        throughput.append(_summary_row(label, runs, n_messages, repeats))
    latency = measure_broadcast_latency(n_subscribers=2, n_versions=30 if quick else 200, interval_s=0.02)
    curve = measure_curve_cost(quick, repeats)
    return {"host": {"platform": platform.platform(), "cpus": mp.cpu_count(), "python": platform.python_version(),
                     "pyzmq": zmq.__version__, "libzmq": zmq.zmq_version(),
                     "load_average_1min_at_end": os.getloadavg()[0]},
            "target_ratio": TARGET_RATIO, "throughput": throughput, "weight_broadcast": latency, "curve": curve}


def measure_curve_cost(quick: bool, repeats: int) -> list[dict[str, Any]]:
    """Case 4: the protocol path encrypted (CURVE, the ZAP authenticator running) against plaintext, both
    sizes, alternating; keys made once in a private temporary folder."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="dvc-bench-keys-") as keys_dir:
        generate_keys(keys_dir)
        for label, n_sequences, n_messages in (("10 sequences", 10, 10 if quick else 40),
                                               ("1 sequence", 1, 40 if quick else 200)):
            runs: dict[str, list[dict[str, float]]] = {"protocol": [], "curve": []}
            for _ in range(repeats):
                for mode in ("protocol", "curve"):
                    runs[mode].append(measure_throughput(mode, n_sequences, n_messages, keys_dir))
            row: dict[str, Any] = {"message": label, "n_messages": n_messages, "repeats": repeats,
                                   "message_mb": runs["protocol"][0]["message_mb"]}
            for mode, measured in runs.items():
                row[f"{mode}_mb_per_s"] = statistics.median(r["mb_per_s"] for r in measured)
                row[f"{mode}_runs_mb_per_s"] = [r["mb_per_s"] for r in measured]
            row["ratio"] = row["curve_mb_per_s"] / row["protocol_mb_per_s"]
            rows.append(row)
    return rows


def print_report(results: dict[str, Any]) -> None:
    print(f"PUSH->PULL over tcp loopback between processes ({results['host']['cpus']} CPUs), median of repeats; "
          "'via the replay': sender -> replay process -> learner-like DEALER, against a bare 2-hop chain")
    print(f"{'message':<30}{'MB':>7}{'bare msg/s':>12}{'bare MB/s':>11}{'proto msg/s':>13}{'proto MB/s':>12}"
          f"{'ratio':>8}{'best':>7}{'target':>8}")
    for row in results["throughput"]:
        verdict = "ok" if row["ratio"] >= TARGET_RATIO else "MISS"
        print(f"{row['message']:<30}{row['message_mb']:>7.1f}{row['bare_messages_per_s']:>12.1f}"
              f"{row['bare_mb_per_s']:>11.0f}{row['protocol_messages_per_s']:>13.1f}{row['protocol_mb_per_s']:>12.0f}"
              f"{row['ratio']:>8.2f}{row['ratio_of_best']:>7.2f}{TARGET_RATIO:>6.1f} {verdict}")
    lat = results["weight_broadcast"]
    print(f"\nPUB->2 SUB weights ({lat['message_mb']:.1f} MB), publish to decoded: p50 {lat['p50_ms']:.2f} ms, "
          f"p99 {lat['p99_ms']:.2f} ms, max {lat['max_ms']:.2f} ms "
          f"({lat['deliveries']}/{lat['expected_deliveries']} deliveries)")
    print("\nCURVE on (encrypted, ZAP authenticator) against the same protocol path in plaintext, median of repeats")
    print(f"{'message':<30}{'MB':>7}{'plain MB/s':>12}{'CURVE MB/s':>12}{'ratio':>8}")
    for row in results.get("curve", []):
        print(f"{row['message']:<30}{row['message_mb']:>7.1f}{row['protocol_mb_per_s']:>12.0f}"
              f"{row['curve_mb_per_s']:>12.0f}{row['ratio']:>8.2f}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer messages and one repeat (a smoke run)")
    parser.add_argument("--output", type=Path, default=RESULTS_PATH)
    args = parser.parse_args()
    results = run(args.quick)
    print_report(results)
    args.output.write_text(json.dumps(results, indent=2) + "\n")
    print(f"\nwrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
