"""JSON-lines logs for the daemon process: one object per line on stderr or in a file.

A log file rotates (``ServeConfig.log_max_bytes``, ``log_backups``: 10 MiB and 5 old files by
default), and request lines pass a ``LogLimiter``, so a flood of refused requests writes a few
lines and one count per interval, never a line per request (docs/DEPLOY.md, "Logs").
"""

from __future__ import annotations

import json
import logging
import logging.handlers
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from deploy.daemon.config import ServeConfig

log = logging.getLogger(__name__)


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts, level, logger, msg, and the record's ``fields`` extra."""

    def format(self, record: logging.LogRecord) -> str:
        d: dict[str, Any] = {
            "ts": round(record.created, 6),
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        fields = getattr(record, "fields", None)
        if isinstance(fields, dict):
            d.update(fields)
        if record.exc_info:
            d["exc"] = self.formatException(record.exc_info)
        return json.dumps(d, default=str)


def configure_logging(cfg: ServeConfig) -> None:
    """Root logging for the daemon process: JSON lines (or plain text) to stderr, or to a file
    that rotates at ``cfg.log_max_bytes`` keeping ``cfg.log_backups`` old files."""
    handler: logging.Handler = (
        logging.handlers.RotatingFileHandler(
            cfg.log_file,
            maxBytes=cfg.log_max_bytes,
            backupCount=cfg.log_backups,
            encoding="utf-8",
        )
        if cfg.log_file
        else logging.StreamHandler(sys.stderr)
    )
    handler.setFormatter(
        JsonFormatter()
        if cfg.log_json
        else logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
    )
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(cfg.log_level.upper())


class LogLimiter:
    """Request lines at a bounded rate. Per ``kind`` (e.g. "refused", "answered"), the first
    ``burst`` lines of each ``interval_s`` window are logged and the rest counted; when a window
    that left lines out ends, one "requests not logged" line gives the count by status.

    ``allow`` decides one line; ``flush`` ends a window that is over (the daemon calls it a few
    times a second, so the count comes out even when the flood has stopped)."""

    def __init__(
        self, burst: int, interval_s: float, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.burst, self.interval_s, self.clock = burst, interval_s, clock
        self._lock = threading.Lock()
        self._start = clock()
        self._logged: Counter[str] = Counter()
        self._left_out: Counter[str] = Counter()

    def allow(self, kind: str, status: int) -> bool:
        with self._lock:
            summary = self._roll()
            if self._logged[kind] < self.burst:
                self._logged[kind] += 1
                ok = True
            else:
                self._left_out[str(status)] += 1
                ok = False
        self._write(summary)
        return ok

    def flush(self, force: bool = False) -> None:
        with self._lock:
            summary = self._roll(force)
        self._write(summary)

    def _roll(self, force: bool = False) -> dict[str, Any] | None:
        now = self.clock()
        if not force and now - self._start < self.interval_s:
            return None
        summary = None
        if self._left_out:
            summary = {
                "count": sum(self._left_out.values()),
                "by_status": dict(self._left_out),
                "window_s": round(now - self._start, 3),
            }
        self._start = now
        self._logged.clear()
        self._left_out.clear()
        return summary

    @staticmethod
    def _write(summary: dict[str, Any] | None) -> None:
        if summary is not None:
            log.warning("requests not logged", extra={"fields": summary})
