"""A progress bar for long runs: env steps and their rate, updates/s, episodes, the latest zeta sigma
kappa xi, ETA. Log lines go above the bar instead of onto its line. Runs that share one terminal
(``dvc-experiment --jobs 2``) print the same figures as a plain line every few minutes instead
(:class:`ProgressLines`)."""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass
from types import TracebackType
from typing import TextIO

from tqdm import tqdm

from disastervc.common.evaluation.report import format_number
from disastervc.common.sim.core import PAPER_METRICS

METRICS_SHOWN = PAPER_METRICS


def progress_postfix(updates_per_s: float, episodes: int, means: dict[str, float]) -> str:
    """What follows the bar's own env-step rate (the one rate shown): updates/s, episodes, and the
    metrics of the latest finished episodes, xi in significant digits (it is often ~1e-4)."""
    parts = [f"{updates_per_s:.2f} upd/s", f"ep {episodes}"]
    parts += [f"{name} {format_number(means[name], 3)}" for name in METRICS_SHOWN if name in means]
    return " | ".join(parts)


@dataclass(frozen=True)
class ProgressLines:
    """Progress as a labelled line every ``every_s`` seconds (and one at the end) instead of a bar:
    bars of parallel runs would overwrite each other's line."""

    label: str
    every_s: float = 300.0


def progress_line(label: str, env_steps: int, total: int, steps_per_s: float, postfix: str) -> str:
    """``label: 120,000/350,000 env steps (34%) | 210 steps/s | ETA 18:15 | <postfix>``."""
    done = min(env_steps, total)
    eta = tqdm.format_interval((total - done) / steps_per_s) if steps_per_s > 0 else "?"
    return (f"{label}: {done:,}/{total:,} env steps ({100 * done / max(total, 1):.0f}%) | {steps_per_s:,.0f} steps/s"
            f" | ETA {eta} | {postfix}")


class _AboveTheBar:
    """A stream for a logging handler that writes each record above the bar (``tqdm.write``)."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream

    def write(self, text: str) -> None:
        tqdm.write(text.removesuffix("\n"), file=self.stream)

    def flush(self) -> None:
        self.stream.flush()


class Progress:
    """tqdm over env steps (so the bar's ETA is the run's), with updates/s and metrics in the postfix.
    While it is open, the root logger's console handlers write through it. With ``lines``, no bar:
    a :func:`progress_line` on stderr every ``lines.every_s`` seconds and one when it closes."""

    def __init__(self, total_env_steps: int, initial: int = 0, enabled: bool = True,
                 lines: ProgressLines | None = None) -> None:
        self.total = total_env_steps
        self.lines = lines if enabled else None
        self._bar = tqdm(total=total_env_steps, initial=min(initial, total_env_steps), unit="step",
                         unit_scale=True, disable=not enabled or lines is not None, file=sys.stderr,
                         dynamic_ncols=True, mininterval=1.0)
        self.enabled = enabled
        self._started = time.perf_counter()
        self._initial = initial
        self._first_updates: int | None = None
        self._last_line_at = self._started
        self._pending_line: str | None = None
        self._redirected: list[tuple[logging.StreamHandler, TextIO]] = []

    def update(self, env_steps: int, updates: int, episodes: int, means: dict[str, float]) -> None:
        if self._first_updates is None:
            self._first_updates = updates
        now = time.perf_counter()
        elapsed = max(now - self._started, 1e-9)
        postfix = progress_postfix((updates - self._first_updates) / elapsed, episodes, means)
        if self.lines is not None:
            self._pending_line = progress_line(self.lines.label, env_steps, self.total,
                                               (env_steps - self._initial) / elapsed, postfix)
            if now - self._last_line_at >= self.lines.every_s:
                self._write_line()
                self._last_line_at = now
            return
        self._bar.set_postfix_str(postfix, refresh=False)
        # the last batch overshoots the budget; past the total, tqdm would drop the percentage and ETA
        self._bar.update(max(0, min(env_steps, self.total) - self._bar.n))

    def _write_line(self) -> None:
        if self._pending_line is not None:
            print(self._pending_line, file=sys.stderr, flush=True)
            self._pending_line = None

    def __enter__(self) -> Progress:
        if self.enabled and self.lines is None:
            for handler in logging.getLogger().handlers:
                if type(handler) is logging.StreamHandler and handler.stream in (sys.stderr, sys.stdout):
                    self._redirected.append((handler, handler.stream))
                    handler.setStream(_AboveTheBar(handler.stream))
        return self

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None,
                 traceback: TracebackType | None) -> None:
        for handler, stream in self._redirected:
            handler.setStream(stream)
        self._redirected.clear()
        self._write_line()
        self._bar.close()
