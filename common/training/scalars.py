"""TensorBoard scalars (real event files under RUN_DIR/tb/)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from types import TracebackType
from typing import Any

from torch.utils.tensorboard import SummaryWriter


def stats_to_dict(stats: Any) -> dict[str, float]:
    """Learner statistics (a dataclass, NamedTuple or dict) as name -> float."""
    if dataclasses.is_dataclass(stats) and not isinstance(stats, type):
        items = dataclasses.asdict(stats).items()
    elif hasattr(stats, "_asdict"):
        items = stats._asdict().items()
    else:
        items = dict(stats).items()
    return {str(k): float(v) for k, v in items if isinstance(v, int | float)}


class ScalarWriter:
    """``add_many(group, values, step)`` writes ``group/name`` scalars; non-finite values are skipped."""

    def __init__(self, folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        self._writer = SummaryWriter(log_dir=str(folder))

    def add_many(self, group: str, values: dict[str, float], step: int) -> None:
        for name, value in values.items():
            if math.isfinite(value):
                self._writer.add_scalar(f"{group}/{name}", value, global_step=step)

    def close(self) -> None:
        self._writer.flush()
        self._writer.close()

    def __enter__(self) -> ScalarWriter:
        return self

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None,
                 traceback: TracebackType | None) -> None:
        self.close()
