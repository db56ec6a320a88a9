"""Where a running cluster's processes spend their time: py-spy samples the actor and the learner of a
real `dvc-cluster up` (2 actors, the full model) and this script writes each one's hottest functions.

Run: ``.venv/bin/python bench/profile_cluster.py [--seconds 20] [--scene city-earthquake]``; writes
bench/profiles/cluster_actor0.txt and cluster_learner.txt (self and inclusive share of the samples
taken while a thread ran on a CPU: time blocked on sockets or locks is not in them). py-spy needs
ptrace rights over the processes (root, or a kernel.yama.ptrace_scope of 0).
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

PROFILE_DIR = Path(__file__).with_name("profiles")
PROFILED = ("actor0", "learner")


def wait_for_pids(run_dir: Path, names: tuple[str, ...], timeout_s: float) -> dict[str, int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        path = run_dir / "processes.json"
        if path.exists():
            live = json.loads(path.read_text())
            pids = {name: live[name]["pid"] for name in names if live.get(name, {}).get("pid")}
            if len(pids) == len(names):
                return pids
        time.sleep(0.5)
    raise SystemExit(f"the cluster did not start {', '.join(names)} within {timeout_s:.0f} s")


def summarise(collapsed: str, title: str, top: int = 25) -> str:
    """Self and inclusive sample shares per function from py-spy's collapsed stacks ("a;b;c count")."""
    own: Counter = Counter()
    inclusive: Counter = Counter()
    total = 0
    for line in collapsed.splitlines():
        stack, _, count_text = line.rpartition(" ")
        if not stack or not count_text.isdigit():
            continue
        count = int(count_text)
        frames = stack.split(";")
        total += count
        own[frames[-1]] += count
        for frame in set(frames):
            inclusive[frame] += count
    lines = [f"# {title}: {total} samples", "", f"{'self':>7} {'incl':>7}  function (file:line)"]
    for frame, count in own.most_common(top):
        lines.append(f"{count / total:>7.1%} {inclusive[frame] / total:>7.1%}  {frame}")
    lines += ["", "hottest inclusive:", ""]
    for frame, count in inclusive.most_common(top):
        lines.append(f"{count / total:>7.1%}  {frame}")
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="sampling time per process")
    parser.add_argument("--warmup", type=float, default=20.0, help="seconds after start-up before sampling")
    parser.add_argument("--scene", default="city-earthquake")
    parser.add_argument("--output", type=Path, default=PROFILE_DIR)
    args = parser.parse_args()
    py_spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    args.output.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as folder:
        run_dir = Path(folder) / "run"
        cluster = subprocess.Popen([sys.executable, "-m", "disastervc.services.coordinator", "up",
                                    "--scene", args.scene, "--actors", "2", "--total-env-steps", str(10**9),
                                    "--run-dir", str(run_dir), "--eval-episodes", "0", "--quiet"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            pids = wait_for_pids(run_dir, PROFILED, timeout_s=120)
            time.sleep(args.warmup)
            # both at once: the same stretch of the run
            recorders = {name: subprocess.Popen([py_spy, "record", "--pid", str(pid), "--duration",
                                                 str(int(args.seconds)), "--rate", "100", "--format", "raw",
                                                 "--nonblocking", "-o", str(Path(folder) / f"{name}.txt")],
                                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
                         for name, pid in pids.items()}
            for name, recorder in recorders.items():
                _, err = recorder.communicate(timeout=args.seconds + 60)
                if recorder.returncode != 0:
                    raise SystemExit(f"py-spy failed on {name}: {err.decode(errors='replace')[-500:]}")
        finally:
            cluster.send_signal(signal.SIGINT)
            cluster.wait(timeout=120)
        for name in PROFILED:
            text = summarise((Path(folder) / f"{name}.txt").read_text(),
                             f"{name} of dvc-cluster up (drl-disastervc, 2 actors, {args.scene}), "
                             f"{args.seconds:.0f} s at 100 Hz, on-CPU samples only")
            (args.output / f"cluster_{name}.txt").write_text(text)
            print(text.split("hottest inclusive")[0])
    print(f"wrote {args.output}/cluster_*.txt")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
