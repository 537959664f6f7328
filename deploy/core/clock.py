"""Clocks for paced loops: absolute deadlines on ``time.monotonic`` or a fake for tests."""

from __future__ import annotations

import time


class WallClock:
    """Real time. ``sleep_until`` sleeps coarsely, then spins the last millisecond."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        while True:
            remaining = t - time.monotonic()
            if remaining <= 0:
                return
            time.sleep(remaining - 0.001 if remaining > 0.002 else 0)


class FakeClock:
    """A clock that only moves when slept on (or advanced by hand). For tests."""

    def __init__(self, t0: float = 0.0) -> None:
        self._t = float(t0)

    def now(self) -> float:
        return self._t

    def sleep_until(self, t: float) -> None:
        self._t = max(self._t, float(t))

    def advance(self, dt: float) -> None:
        self._t += float(dt)
