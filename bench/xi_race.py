"""The time-to-xi race, read the same way on both sides: from per-episode logs.

Each side writes one JSON line per finished episode with its wall-clock ``time`` (epoch seconds) and
its ``xi`` (eq 7): ours from each actor's episode log (``dvc-actor --episode-log``, RUN_DIR/episodes/),
RLlib's from the env wrapper of ``bench_rllib.py``. :func:`seconds_to_xi` is the one criterion both
sides stop on and are scored by: the first time the mean xi of the last :data:`XI_WINDOW` finished
episodes (over all actors or env runners, in time order) reaches the target. Time counts from the start
of the training (ours: the coordinator's launch, processes not yet started; RLlib's: the algorithm's
build, its env runners not yet started, Ray itself already up).

Imported by the bench scripts from this folder under both interpreters (the project's and RLlib's).
"""

from __future__ import annotations

import statistics
from collections import deque
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from disastervc.services.actor.service import read_episode_log

XI_WINDOW = 10
"""Finished episodes the criterion averages over."""


def read_episode_lines(paths: Iterable[Path]) -> list[dict[str, Any]]:
    """Every whole line of the episode logs ``paths`` (read_episode_log: a last line cut short by a writer
    still writing is left for the next read) that has a time and an xi, in time order."""
    lines = [line for path in paths if path.exists() for line in read_episode_log(path)
             if isinstance(line, dict) and "time" in line and "xi" in line]
    return sorted(lines, key=lambda line: line["time"])


def seconds_to_xi(lines: list[dict[str, Any]], started_epoch: float, xi_target: float,
                  window: int = XI_WINDOW) -> float | None:
    """Seconds from ``started_epoch`` to the first finished episode at which the mean xi of the last
    ``window`` episodes reaches ``xi_target``; None if it never does."""
    recent: deque[float] = deque(maxlen=window)
    for line in lines:
        recent.append(float(line["xi"]))
        if len(recent) == window and sum(recent) / window >= xi_target:
            return float(line["time"]) - started_epoch
    return None


def xi_curve(lines: list[dict[str, Any]], started_epoch: float) -> list[list[float]]:
    """(seconds since the start, xi) of every finished episode, for plots and for reading again."""
    return [[round(float(line["time"]) - started_epoch, 3), float(line["xi"])] for line in lines]


def race_summary(seconds: list[float | None], cap_s: float) -> dict[str, Any]:
    """Median and spread of one side's seeds. A seed that did not reach the target counts as the cap (a
    censored time: the median is still exact when most seeds reached it); the median is None (not
    reached) when at least half of the seeds did not."""
    if not seconds:
        return {"seeds": 0, "reached": 0, "median_s": None, "min_s": None, "max_s": None, "cap_s": cap_s}
    censored = [cap_s if value is None else value for value in seconds]
    reached = [value for value in seconds if value is not None]
    median = statistics.median(censored)
    return {"seeds": len(seconds), "reached": len(reached),
            "median_s": None if len(reached) * 2 <= len(seconds) else median,
            "min_s": min(reached) if reached else None, "max_s": max(reached) if reached else None,
            "cap_s": cap_s, "per_seed_s": seconds}
