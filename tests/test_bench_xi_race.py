"""bench/xi_race.py: the one time-to-xi criterion both sides of the race are read by."""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from xi_race import read_episode_lines, seconds_to_xi, xi_curve  # noqa: E402


def write(path: Path, lines: list[dict], tail: str = "") -> None:
    path.write_text("".join(json.dumps(line) + "\n" for line in lines) + tail)


def test_the_logs_of_several_writers_are_read_in_time_order_and_a_cut_line_waits(tmp_path):
    write(tmp_path / "a.jsonl", [{"time": 10.0, "xi": 0.1}, {"time": 30.0, "xi": 0.3}], tail='{"time": 40.0, "x')
    write(tmp_path / "b.jsonl", [{"time": 20.0, "xi": 0.2}])
    lines = read_episode_lines([tmp_path / "a.jsonl", tmp_path / "b.jsonl", tmp_path / "absent.jsonl"])
    assert [line["time"] for line in lines] == [10.0, 20.0, 30.0]
    assert xi_curve(lines, 5.0) == [[5.0, 0.1], [15.0, 0.2], [25.0, 0.3]]


def test_the_criterion_is_the_mean_of_the_last_window_of_episodes():
    lines = [{"time": float(t), "xi": xi} for t, xi in enumerate([0.0, 0.0, 0.9, 0.0, 0.3, 0.3, 0.3], start=100)]
    # windows of 3: 0.3, 0.3, 0.4 (t = 104), ...
    assert seconds_to_xi(lines, 100.0, 0.35, window=3) == 4.0
    assert seconds_to_xi(lines, 100.0, 0.5, window=3) is None
    assert seconds_to_xi(lines[:2], 100.0, 0.0, window=3) is None  # fewer episodes than the window
