"""A progress bar for long runs: env steps/s, updates/s, episodes, the latest zeta sigma kappa xi, ETA."""

from __future__ import annotations

import sys
import time
from types import TracebackType

from tqdm import tqdm


def progress_postfix(env_steps_per_s: float, updates_per_s: float, episodes: int,
                     means: dict[str, float]) -> str:
    parts = [f"{env_steps_per_s:,.0f} steps/s", f"{updates_per_s:.2f} upd/s", f"ep {episodes}"]
    for name in ("zeta", "sigma", "kappa", "xi"):
        if name in means:
            parts.append(f"{name} {means[name]:.3f}")
    return " | ".join(parts)


class Progress:
    """tqdm over env steps (so the bar's ETA is the run's), with rates in the postfix."""

    def __init__(self, total_env_steps: int, initial: int = 0, enabled: bool = True) -> None:
        self._bar = tqdm(total=total_env_steps, initial=initial, unit="step", unit_scale=True,
                         disable=not enabled, file=sys.stderr, dynamic_ncols=True, mininterval=1.0)
        self._started = time.perf_counter()
        self._first_steps = initial
        self._first_updates: int | None = None

    def update(self, env_steps: int, updates: int, episodes: int, means: dict[str, float]) -> None:
        if self._first_updates is None:
            self._first_updates = updates
        elapsed = max(time.perf_counter() - self._started, 1e-9)
        self._bar.set_postfix_str(progress_postfix((env_steps - self._first_steps) / elapsed,
                                                   (updates - self._first_updates) / elapsed,
                                                   episodes, means), refresh=False)
        self._bar.update(max(0, env_steps - self._bar.n))

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None,
                 traceback: TracebackType | None) -> None:
        self._bar.close()
