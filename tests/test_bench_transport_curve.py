"""bench/bench_transport.py's CURVE case: the encrypted protocol path really runs between two processes,
and bench/run_all.py puts it beside plaintext."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import bench_transport  # noqa: E402  (bench/ is scripts, not a package)
import run_all  # noqa: E402

from disastervc.common.wire.security import generate_keys  # noqa: E402


def test_curve_mode_moves_every_batch_between_processes(tmp_path):
    generate_keys(tmp_path / "keys")
    measured = bench_transport.measure_throughput("curve", 1, 3, str(tmp_path / "keys"))
    # 3 timed batches of one sequence (3.2 MB each) arrived decoded, through CURVE
    assert measured["message_mb"] == pytest.approx(3.2, rel=0.05)
    assert measured["mb_per_s"] > 0


def test_curve_mode_without_keys_is_refused():
    with pytest.raises(ValueError, match="keys_dir"):
        bench_transport.measure_throughput("curve", 1, 3)


def test_run_all_puts_the_curve_rows_beside_plaintext():
    transport = {"target_ratio": 0.8, "throughput": [],
                 "weight_broadcast": {"message_mb": 10.0, "p50_ms": 5.0, "p99_ms": 9.0},
                 "curve": [{"message": "10 sequences", "message_mb": 32.0, "protocol_mb_per_s": 1000.0,
                            "curve_mb_per_s": 250.0, "ratio": 0.25}]}
    (curve,) = [r for r in run_all.summary_rows({"transport": transport}) if r["figure"].startswith("CURVE on")]
    assert curve["ours"] == 250.0 and curve["reference"] == 1000.0 and curve["ratio"] == 0.25
    assert curve["verdict"] == "n/a"
