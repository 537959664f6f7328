"""Cycle timing for paced control loops: absolute-deadline pacing, per-section timings, overruns.

Two time bases are kept apart on purpose:

- the *pacing clock* (``deploy.core.interfaces.Clock``) sets the deadlines; in the simulator it is simulated
  time, on a robot it is ``time.monotonic``;
- the *wall timer* (``time.perf_counter`` by default) measures how long each section of a cycle
  really took on this machine. That is what ``update_hz_max`` (the rate the loop could run at here)
  is computed from, even when the loop itself runs on simulated time.

Typical use::

    timer = CycleTimer(period_s=0.1)
    rate = Rate(clock, hz=10)
    while running:
        with timer.cycle():
            with timer.section("capture"):
                frame = camera.read()
            ...
        if rate.sleep():
            timer.count_overrun()
    log.info("timing %s", timer.summary())
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from deploy.core.interfaces import Clock

log = logging.getLogger(__name__)

#: The sections of one IVS correction cycle, in order.
SECTIONS: tuple[str, ...] = ("capture", "preprocess", "infer", "command")


class Rate:
    """Pace a loop on absolute deadlines ``t0 + k * period`` of an injected clock.

    ``sleep()`` waits for the next deadline. When the work overran it (the deadline is already in
    the past), the missed deadlines are skipped rather than run back to back, and ``sleep`` returns
    True so the caller can count the overrun.
    """

    def __init__(self, clock: Clock, hz: float) -> None:
        if not (hz > 0 and math.isfinite(hz)):
            raise ValueError(f"rate must be a positive finite number of Hz, got {hz!r}")
        self.clock = clock
        self.period = 1.0 / float(hz)
        self.t0 = clock.now()
        self._k = 1  # index of the next deadline; deadlines are t0 + k * period (no drift)
        self.overruns = 0

    @property
    def next_deadline(self) -> float:
        return self.t0 + self._k * self.period

    def sleep(self) -> bool:
        """Sleep until the next deadline; return True if the last cycle overran its deadline."""
        now = self.clock.now()
        overrun = now > self.next_deadline
        if overrun:
            self._k = math.floor((now - self.t0) / self.period) + 1
            self.overruns += 1
        self.clock.sleep_until(self.next_deadline)
        self._k += 1
        return overrun


def _stats_ms(samples_s: list[float]) -> dict[str, float | int]:
    """n, mean, p50, p99 and max of a list of durations, in milliseconds."""
    if not samples_s:
        return {"n": 0, "mean_ms": 0.0, "p50_ms": 0.0, "p99_ms": 0.0, "max_ms": 0.0}
    a = np.asarray(samples_s, dtype=float) * 1e3
    return {
        "n": int(a.size),
        "mean_ms": float(a.mean()),
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


class CycleTimer:
    """Collect wall-clock durations per section and per cycle, and count overruns.

    Sections may be any names; ``SECTIONS`` are always reported (with n = 0 if unused) so every
    summary has the same keys. Timers can be merged (``merge``) to summarise many runs together.
    """

    def __init__(
        self,
        period_s: float | None = None,
        sections: Iterable[str] = SECTIONS,
        timer: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.period_s = period_s
        self._timer = timer
        self._samples: dict[str, list[float]] = {name: [] for name in sections}
        self._cycles: list[float] = []
        self._latency: list[float] = []  # capture-to-command, on the pacing clock
        self.overruns = 0  # deadlines missed on the pacing clock
        self.wall_overruns = 0  # cycles whose wall time exceeded period_s

    @contextmanager
    def section(self, name: str) -> Iterator[None]:
        """Time the body under ``name`` (recorded even when the body raises)."""
        start = self._timer()
        try:
            yield
        finally:
            self._samples.setdefault(name, []).append(self._timer() - start)

    @contextmanager
    def cycle(self) -> Iterator[None]:
        """Time one whole cycle (all its sections). Cycles that raise are not recorded."""
        start = self._timer()
        yield
        self.add_cycle(self._timer() - start)

    def add(self, name: str, duration_s: float) -> None:
        """Record a section duration measured elsewhere."""
        self._samples.setdefault(name, []).append(float(duration_s))

    def add_cycle(self, duration_s: float) -> None:
        """Record one cycle's wall duration (and a wall overrun if it exceeded the period)."""
        self._cycles.append(float(duration_s))
        if self.period_s is not None and duration_s > self.period_s:
            self.wall_overruns += 1

    def add_latency(self, seconds: float) -> None:
        """Record one command's capture-to-command latency: the pacing clock's time when the
        command was sent less the capture time its frame carries (same clock). Non-finite or
        negative values (a frame stamped after it was used) are not latencies and are dropped."""
        v = float(seconds)
        if math.isfinite(v) and v >= 0.0:
            self._latency.append(v)

    def latency_samples(self) -> list[float]:
        """The raw capture-to-command latencies (s)."""
        return list(self._latency)

    def count_overrun(self, n: int = 1) -> None:
        self.overruns += int(n)

    @property
    def cycles(self) -> int:
        return len(self._cycles)

    def samples(self, name: str) -> list[float]:
        """The raw durations (s) recorded under ``name``."""
        return list(self._samples.get(name, []))

    def cycle_samples(self) -> list[float]:
        return list(self._cycles)

    def merge(self, other: CycleTimer) -> None:
        """Add all samples and counts of ``other`` to this timer."""
        for name, values in other._samples.items():
            self._samples.setdefault(name, []).extend(values)
        self._cycles.extend(other._cycles)
        self._latency.extend(other._latency)
        self.overruns += other.overruns
        self.wall_overruns += other.wall_overruns

    def summary(self) -> dict[str, Any]:
        """A JSON-ready dict: per section and per cycle n/mean/p50/p99/max (ms) of wall time,
        ``capture_to_command`` (the same statistics of ``add_latency``, on the pacing clock),
        overrun counts, and ``update_hz_max`` = 1 / median cycle wall time (0 when no cycle was
        recorded)."""
        cycle = _stats_ms(self._cycles)
        p50 = cycle["p50_ms"]
        return {
            "cycles": len(self._cycles),
            "period_ms": None if self.period_s is None else self.period_s * 1e3,
            "overruns": self.overruns,
            "wall_overruns": self.wall_overruns,
            "sections": {name: _stats_ms(v) for name, v in self._samples.items()},
            "cycle": cycle,
            "capture_to_command": _stats_ms(self._latency),
            "update_hz_max": (1e3 / p50) if p50 > 0 else 0.0,
        }

    def log_summary(self, label: str = "cycle timing", level: int = logging.INFO) -> None:
        """Log a one-line summary (p50/p99/max per section)."""
        s = self.summary()
        parts = [
            f"{name} {st['p50_ms']:.2f}/{st['p99_ms']:.2f}/{st['max_ms']:.2f}"
            for name, st in s["sections"].items()
            if st["n"]
        ]
        log.log(
            level,
            "%s: %d cycles, overruns %d (wall %d), p50/p99/max ms: %s; update_hz_max %.1f",
            label,
            s["cycles"],
            s["overruns"],
            s["wall_overruns"],
            ", ".join(parts) or "-",
            s["update_hz_max"],
        )
