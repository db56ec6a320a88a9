"""Per-actor fairness of the replay's intake: the pure FairIntake, and a real dvc-replay process that
an actor with four connections floods while a normal actor with one sends as fast as it is let."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
import zmq
from wire_helpers import TINY_UNROLL_LENGTH as STEPS
from wire_helpers import Sockets, trajectory_arrays

from disastervc.common.wire.protocol import decode, encode
from disastervc.common.wire.sockets import recv_message, send_message
from disastervc.services.coordinator.cluster import free_port
from disastervc.services.coordinator.scrape import parse_samples, scrape_text, total
from disastervc.services.replay.intake import FairIntake

WINDOW = 32  # ClusterConfig.intake_window_batches
NORMAL, FLOODER = 0, 1


def test_an_actor_over_its_share_waits_for_the_others_and_a_lone_actor_never_does():
    intake: FairIntake[str] = FairIntake(window=8, max_share=1.25)
    for _ in range(20):
        assert not intake.over_share(FLOODER)  # alone in the window: every slot is its share
        intake.taken(FLOODER)
    assert not intake.over_share(NORMAL)
    intake.taken(NORMAL)
    assert intake.over_share(FLOODER)  # 7 of the last 8 > 1.25 x an equal share of 4
    assert intake.set_aside(FLOODER, "f1") and intake.has_set_aside(FLOODER)
    assert not intake.set_aside(FLOODER, "f2")  # one set aside per actor: the next is refused
    assert intake.next_set_aside(only_within_share=True) is None
    for _ in range(3):
        intake.taken(NORMAL)
    assert intake.next_set_aside(only_within_share=True) == (FLOODER, "f1")  # 4 of 8: within its share again
    assert intake.set_aside(FLOODER, "f3") and intake.next_set_aside(only_within_share=False) == (FLOODER, "f3")
    assert len(intake) == 0 and intake.drain() == []


def test_fairness_off_and_bad_settings():
    intake: FairIntake[str] = FairIntake(window=0)
    for _ in range(100):
        intake.taken(FLOODER)
    assert not intake.over_share(FLOODER)
    with pytest.raises(ValueError, match="window must be an integer >= 0"):
        FairIntake(window=-1)
    with pytest.raises(ValueError, match="max_share must be a number >= 1"):
        FairIntake(window=8, max_share=0.5)


@pytest.mark.timeout(120)
def test_a_flooding_actor_cannot_starve_a_normal_one(tmp_path: Path):
    addresses = {name: f"tcp://127.0.0.1:{free_port()}" for name in ("trajectories", "batches")}
    metrics_port = free_port()
    config = tmp_path / "replay.toml"
    config.write_text('[train]\nscene = "tiny"\nactors = 2\n')
    replay = subprocess.Popen(
        [sys.executable, "-m", "disastervc.services.replay", "--config", str(config),
         *[f"--{name}={address}" for name, address in addresses.items()], "--metrics-port", str(metrics_port),
         "--log-file", str(tmp_path / "replay.log"), "--bm", "4", "--bk", "1"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sockets = Sockets()
    try:
        # every pipe full all the time (SNDHWM 4, sends whenever there is room): the flooder's 4
        # connections would get 4 of every 5 slots from ZeroMQ's per-connection fair queueing
        senders = [(sockets.make(zmq.PUSH, connect=addresses["trajectories"]), actor)
                   for actor in (NORMAL, FLOODER, FLOODER, FLOODER, FLOODER)]
        learner = sockets.make(zmq.DEALER, connect=addresses["batches"])
        payloads = {actor: trajectory_arrays(float(actor), steps=STEPS) for actor in (NORMAL, FLOODER)}
        served: list[int] = []
        outstanding, seq = 0, 0
        deadline = time.monotonic() + 90
        while len(served) < 3 * WINDOW + 16 and time.monotonic() < deadline:
            for connection, (sock, actor) in enumerate(senders):
                seq += 1  # one sender name per connection, as each process has its own (Peer's SequenceGuard)
                send_message(sock, encode("trajectory", payloads[actor], {"actor_id": actor, "episodes": []}, seq,
                                          f"actor{actor}/{connection}"), zmq.NOBLOCK)
            while outstanding < 4:  # as a learner does, within the replay's cap of outstanding requests
                seq += 1
                assert send_message(learner, encode("batch_request", {}, {"batch_size": STEPS}, seq, "learner"))
                outstanding += 1
            frames = recv_message(learner, 20)
            if frames is not None:
                outstanding -= 1
                served.append(int(decode(frames).meta["actor_id"]))  # b_K = 1: each batch taken is served once
        assert replay.poll() is None, "the replay died under the flood"
        assert len(served) >= 3 * WINDOW, f"only {len(served)} batches served in 90 s"
        after_warmup = Counter(served[WINDOW:])  # the window starts empty: its first fill is anyone's
        normal_share = after_warmup[NORMAL] / sum(after_warmup.values())
        assert normal_share >= 0.3, f"the normal actor got {normal_share:.0%} of the batches taken ({after_warmup})"
        samples = parse_samples(scrape_text("127.0.0.1", metrics_port) or "")
        refused = total(samples, "dvc_replay_intake_batches_total", actor=str(FLOODER), outcome="refused")
        assert refused > 0 and total(samples, "dvc_trajectory_batches_rejected_total", reason="over_share") == refused
        assert total(samples, "dvc_replay_intake_batches_total", actor=str(NORMAL), outcome="accepted") > 0
    finally:
        sockets.close()
        if replay.poll() is None:
            replay.send_signal(signal.SIGTERM)
        assert replay.wait(timeout=30) == 0
