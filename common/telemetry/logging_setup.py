"""Process logging: every line names its time (UTC), service, pid and module; floods are capped.

A receiver that rejects a malformed message logs a warning, and a misbehaving peer can send
thousands a second, so :class:`RateLimitFilter` (per message template) and
:class:`RateLimitedLogger` (per explicit key, e.g. the rejection reason) let the first line
through, drop repeats for ``interval_s``, and then say how many were dropped.
"""

from __future__ import annotations

import logging
import sys
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

Clock = Callable[[], float]

LOG_FORMAT = ("%(asctime)s %(levelname)s %(service)s[%(process)d] %(name)s (%(module)s:%(lineno)d): "
              "%(message)s")
"""``2025-01-31T12:00:00.123Z WARNING replay[4242] disastervc.services.replay.service (service:88): ...``"""

_DECISION_ATTR = "_dvc_rate_limit_admitted"


class _UtcFormatter(logging.Formatter):
    """ISO 8601 in UTC with milliseconds, so lines from several hosts sort together."""

    def formatTime(self, record: logging.LogRecord, datefmt: str | None = None) -> str:  # noqa: N802
        seconds = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
        return f"{seconds}.{int(record.msecs):03d}Z"


class _ServiceFilter(logging.Filter):
    """Stamps the service name on every record a handler sees, third-party loggers' included."""

    def __init__(self, service: str) -> None:
        super().__init__()
        self.service = service

    def filter(self, record: logging.LogRecord) -> bool:
        record.service = self.service
        return True


class _RateLimiter:
    """Per key: admit once per ``interval_s``, counting what was held back meanwhile."""

    def __init__(self, interval_s: float, clock: Clock, max_keys: int) -> None:
        if not interval_s > 0 or max_keys < 1:
            raise ValueError(f"need interval_s > 0 and max_keys >= 1, got {interval_s!r}, {max_keys!r}")
        self.interval_s = interval_s
        self._clock = clock
        self._max_keys = max_keys
        self._state: OrderedDict[Any, list[float | int]] = OrderedDict()  # key -> [last admitted, suppressed]

    def admit(self, key: Any) -> tuple[bool, int]:
        """(admitted, how many were suppressed since the last admitted one)."""
        now = self._clock()
        state = self._state.get(key)
        if state is not None and now - state[0] < self.interval_s:
            state[1] += 1
            return False, 0
        suppressed = int(state[1]) if state is not None else 0
        self._state[key] = [now, 0]
        self._state.move_to_end(key)
        if len(self._state) > self._max_keys:
            self._state.popitem(last=False)
        return True, suppressed


def _note_suppressed(message: str, suppressed: int, interval_s: float) -> str:
    return f"{message} [{suppressed} similar messages suppressed in the last {interval_s:g} s]"


class RateLimitFilter(logging.Filter):
    """Drops repeats of one (logger, level, template) within ``interval_s``; levels below
    ``min_level`` pass untouched. One instance may sit on several handlers: the decision is made
    once per record."""

    def __init__(self, interval_s: float = 10.0, *, min_level: int = logging.WARNING,
                 clock: Clock = time.monotonic, max_keys: int = 1024) -> None:
        super().__init__()
        self.min_level = min_level
        self._limiter = _RateLimiter(interval_s, clock, max_keys)

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < self.min_level:
            return True
        decided = getattr(record, _DECISION_ATTR, None)
        if decided is not None:
            return bool(decided)
        admitted, suppressed = self._limiter.admit((record.name, record.levelno, str(record.msg)))
        if admitted and suppressed:
            record.msg = _note_suppressed(record.getMessage(), suppressed, self._limiter.interval_s)
            record.args = ()
        setattr(record, _DECISION_ATTR, admitted)
        return admitted


class RateLimitedLogger:
    """Wraps a logger; each call names a key (e.g. ``f"rejected:{reason}"``) that is rate-limited."""

    def __init__(self, logger: logging.Logger, interval_s: float = 10.0, *, clock: Clock = time.monotonic,
                 max_keys: int = 1024) -> None:
        self.logger = logger
        self._limiter = _RateLimiter(interval_s, clock, max_keys)

    def log(self, level: int, key: str, msg: str, *args: object) -> bool:
        """Logs unless ``key`` was logged less than ``interval_s`` ago; returns whether it logged."""
        return self._log(level, key, msg, args, stacklevel=3)

    def warning(self, key: str, msg: str, *args: object) -> bool:
        return self._log(logging.WARNING, key, msg, args, stacklevel=3)

    def error(self, key: str, msg: str, *args: object) -> bool:
        return self._log(logging.ERROR, key, msg, args, stacklevel=3)

    def info(self, key: str, msg: str, *args: object) -> bool:
        return self._log(logging.INFO, key, msg, args, stacklevel=3)

    def _log(self, level: int, key: str, msg: str, args: tuple[object, ...], stacklevel: int) -> bool:
        if not self.logger.isEnabledFor(level):
            return False
        admitted, suppressed = self._limiter.admit(key)
        if admitted:
            text = msg % args if args else msg
            if suppressed:
                text = _note_suppressed(text, suppressed, self._limiter.interval_s)
            # already rate-limited by key: the handlers' per-template limit must not merge the keys
            self.logger.log(level, "%s", text, stacklevel=stacklevel, extra={_DECISION_ATTR: True})
        return admitted


def setup_logging(service: str, log_file: Path | None = None, level: int | str = logging.INFO, *,
                  rate_limit_s: float | None = 10.0) -> logging.Logger:
    """Configures the root logger for one process: stderr, plus ``log_file`` if given.

    Calling it again replaces the handlers it installed before (and closes them). Repeated
    warnings are rate-limited per template unless ``rate_limit_s`` is None. Returns the root logger.
    """
    root = logging.getLogger()
    reset_logging()
    formatter = _UtcFormatter(LOG_FORMAT)
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    if log_file is not None:
        log_file = Path(log_file)
        log_file.parent.mkdir(parents=True, exist_ok=True)
        handlers.append(logging.FileHandler(log_file, encoding="utf-8"))
    shared_limit = RateLimitFilter(rate_limit_s) if rate_limit_s is not None else None
    for handler in handlers:
        handler.setFormatter(formatter)
        handler.addFilter(_ServiceFilter(service))
        if shared_limit is not None:
            handler.addFilter(shared_limit)
        setattr(handler, "_dvc_installed", True)  # noqa: B010 - a marker, not a declared attribute
        root.addHandler(handler)
    root.setLevel(level)
    logging.captureWarnings(True)
    return root


def reset_logging() -> None:
    """Removes and closes the handlers :func:`setup_logging` installed (tests, re-configuration)."""
    root = logging.getLogger()
    for handler in list(root.handlers):
        if getattr(handler, "_dvc_installed", False):
            root.removeHandler(handler)
            handler.close()
    logging.captureWarnings(False)
