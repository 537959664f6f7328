"""Capture stamps from a sensor's clock onto the control loop's clock.

The servo compares a frame's ``t`` with its loop clock (``time.monotonic`` on the robot), so
every camera reader puts its frames' capture times on that clock, whatever the source says:

- **epoch stamps** (ROS header stamps, which are ROS time, the system clock unless
  ``use_sim_time``; RealSense ``system_time`` and ``global_time``, ms since the epoch): the
  frame's age is measured on the system clock and taken off the loop clock's now. A stamp
  more than ``max_future_s`` ahead of the system clock (clocks out of step) counts as age 0
  and is logged once;
- **device stamps** (RealSense ``hardware_clock``: ms on the camera's own counter, of unknown
  origin): anchored to the loop clock by the smallest arrival-minus-stamp offset seen (the
  frame that came through fastest), re-anchored when the counter goes back (the camera
  restarted it) or runs ahead of the loop clock by more than ``reanchor_s``. A frozen counter then gives frames that
  age as the loop clock moves on, and the stale-frame check sees them.

A source with no stamp at all (an OpenCV capture) is stamped on arrival by its reader.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

log = logging.getLogger(__name__)


class StampMapper:
    """Maps one source's stamps (s) onto the loop clock (module docstring)."""

    def __init__(
        self,
        loop_now: Callable[[], float] = time.monotonic,
        wall_now: Callable[[], float] = time.time,
        max_future_s: float = 0.05,
        reanchor_s: float = 1.0,
    ) -> None:
        self.loop_now, self.wall_now = loop_now, wall_now
        self.max_future_s, self.reanchor_s = max_future_s, reanchor_s
        self._offset: float | None = None  # device stamps: loop time minus stamp
        self._last: float | None = None  # the last device stamp
        self._warned = False

    def from_epoch(self, stamp_s: float) -> float:
        """An epoch stamp (s since 1970 on the system clock) on the loop clock."""
        now_loop, now_wall = self.loop_now(), self.wall_now()
        if not math.isfinite(stamp_s):
            return math.nan  # the servo counts a non-finite stamp as stale
        age = now_wall - float(stamp_s)
        if age < -self.max_future_s and not self._warned:
            self._warned = True
            log.warning(
                "camera stamps run %.3f s ahead of this machine's clock: synchronise the "
                "clocks (chrony); their frames count as new on arrival",
                -age,
            )
        return now_loop - max(age, 0.0)

    def from_device(self, stamp_s: float) -> float:
        """A device-clock stamp (s on the sensor's own counter) on the loop clock."""
        if not math.isfinite(stamp_s):
            return math.nan
        stamp = float(stamp_s)
        offset = self.loop_now() - stamp
        back = self._last is not None and stamp < self._last  # the counter restarted
        ahead = self._offset is not None and offset < self._offset - self.reanchor_s
        if self._offset is None or back or ahead:
            if self._offset is not None:
                log.warning("camera clock jumped by %.3f s: re-anchored", self._offset - offset)
            self._offset = offset
        else:  # a repeated stamp (a frozen counter) keeps its time, and so ages
            self._offset = min(self._offset, offset)
        self._last = stamp
        return stamp + self._offset


def ros_stamp(msg: object) -> float | None:
    """A ROS 1 / ROS 2 message's header stamp in s (ROS time), or None without one."""
    st = getattr(getattr(msg, "header", None), "stamp", None)
    if st is None:
        return None
    if hasattr(st, "to_sec"):
        return float(st.to_sec())
    if hasattr(st, "nanosec"):
        return float(st.sec) + 1e-9 * float(st.nanosec)
    return float(st.secs) + 1e-9 * float(st.nsecs)


#: RealSense timestamp domains (``rs.timestamp_domain``) whose stamps are epoch ms
EPOCH_DOMAINS = ("system_time", "global_time")


def realsense_stamp(frame: object, mapper: StampMapper) -> float:
    """A pyrealsense2 frame's capture time on the loop clock: ``get_timestamp()`` (ms) in its
    ``get_frame_timestamp_domain()`` (``hardware_clock``: the camera's counter;
    ``system_time`` / ``global_time``: the epoch)."""
    ms = float(frame.get_timestamp())  # type: ignore[attr-defined]
    domain_of = getattr(frame, "get_frame_timestamp_domain", None)
    domain = str(domain_of()) if callable(domain_of) else "hardware_clock"
    if any(d in domain for d in EPOCH_DOMAINS):
        return mapper.from_epoch(1e-3 * ms)
    return mapper.from_device(1e-3 * ms)
