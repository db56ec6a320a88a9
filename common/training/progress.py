"""A progress bar for long runs: env steps and their rate, updates/s, episodes, the latest zeta sigma
kappa xi, ETA. Log lines go above the bar instead of onto its line."""

from __future__ import annotations

import logging
import sys
import time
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
    While it is open, the root logger's console handlers write through it."""

    def __init__(self, total_env_steps: int, initial: int = 0, enabled: bool = True) -> None:
        self.total = total_env_steps
        self._bar = tqdm(total=total_env_steps, initial=min(initial, total_env_steps), unit="step",
                         unit_scale=True, disable=not enabled, file=sys.stderr, dynamic_ncols=True,
                         mininterval=1.0)
        self.enabled = enabled
        self._started = time.perf_counter()
        self._first_updates: int | None = None
        self._redirected: list[tuple[logging.StreamHandler, TextIO]] = []

    def update(self, env_steps: int, updates: int, episodes: int, means: dict[str, float]) -> None:
        if self._first_updates is None:
            self._first_updates = updates
        elapsed = max(time.perf_counter() - self._started, 1e-9)
        self._bar.set_postfix_str(progress_postfix((updates - self._first_updates) / elapsed, episodes, means),
                                  refresh=False)
        # the last batch overshoots the budget; past the total, tqdm would drop the percentage and ETA
        self._bar.update(max(0, min(env_steps, self.total) - self._bar.n))

    def __enter__(self) -> Progress:
        if self.enabled:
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
        self._bar.close()
