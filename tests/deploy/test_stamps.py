"""Every camera's capture times land on the loop clock, whatever the sensor's clock domain."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from deploy.core.clock import FakeClock
from deploy.policy.servo import ServoConfig
from deploy.vision.camera import CameraConfig, RosImageCamera
from deploy.vision.stamps import StampMapper, realsense_stamp

MAX_AGE = ServoConfig().max_frame_age_s


class Clocks:
    """The loop clock (monotonic, from 100 s) and the system clock (the epoch)."""

    def __init__(self) -> None:
        self.loop, self.wall = 100.0, 1.7e9

    def advance(self, dt: float) -> None:
        self.loop += dt
        self.wall += dt


def rs_frame(ms: float, domain: str) -> SimpleNamespace:
    return SimpleNamespace(
        get_timestamp=lambda: ms, get_frame_timestamp_domain=lambda: f"timestamp_domain.{domain}"
    )


@pytest.mark.parametrize("domain", ["system_time", "global_time"])
def test_realsense_epoch_domains_give_the_frame_s_age(domain: str) -> None:
    c = Clocks()
    m = StampMapper(lambda: c.loop, lambda: c.wall)
    fresh = realsense_stamp(rs_frame(1e3 * (c.wall - 0.03), domain), m)
    old = realsense_stamp(rs_frame(1e3 * (c.wall - 1.0), domain), m)
    assert c.loop - fresh == pytest.approx(0.03) and c.loop - fresh < MAX_AGE
    assert c.loop - old == pytest.approx(1.0) and c.loop - old > MAX_AGE  # stale: it fires


def test_realsense_hardware_clock_is_anchored_and_a_frozen_counter_ages() -> None:
    c = Clocks()
    m = StampMapper(lambda: c.loop, lambda: c.wall)
    device_ms = 5_000.0  # the camera's counter: no relation to either clock
    ts = []
    for _ in range(10):  # 30 fps, arriving 10-20 ms after capture
        ts.append(realsense_stamp(rs_frame(device_ms, "hardware_clock"), m))
        device_ms += 33.3
        c.advance(0.0333)
    assert all(c.loop - t < MAX_AGE for t in ts[-3:])  # live frames are fresh
    frozen = realsense_stamp(rs_frame(device_ms - 33.3, "hardware_clock"), m)
    c.advance(1.0)
    again = realsense_stamp(rs_frame(device_ms - 33.3, "hardware_clock"), m)
    assert again == pytest.approx(frozen) and c.loop - again > MAX_AGE  # stale: it fires
    # a counter that restarts is re-anchored, not read as 5 s in the past
    restarted = realsense_stamp(rs_frame(10.0, "hardware_clock"), m)
    assert abs(c.loop - restarted) < 0.05


def test_ros_stamps_are_ros_time_mapped_to_the_loop_clock() -> None:
    clock = FakeClock(42.0)  # the loop clock, nothing like the epoch
    cam = RosImageCamera("/image", CameraConfig(), clock=clock)
    cam._stamps = StampMapper(clock.now, lambda: 1.7e9)  # ROS time (the epoch) now
    img = np.zeros((4, 6, 3), np.uint8)

    def msg(stamp: float) -> SimpleNamespace:
        sec = math.floor(stamp)
        return SimpleNamespace(
            header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=int((stamp - sec) * 1e9))),
            encoding="rgb8", height=4, width=6, step=18, is_bigendian=0, data=img.tobytes(),
        )  # fmt: skip

    cam.on_image(msg(1.7e9 - 0.02))
    f = cam.read()
    assert clock.now() - f.t == pytest.approx(0.02, abs=1e-6)
    cam.on_image(msg(1.7e9 - 2.0))  # a frame that sat two seconds in a queue
    f = cam.read()
    assert clock.now() - f.t == pytest.approx(2.0, abs=1e-6) and clock.now() - f.t > MAX_AGE


def test_clock_skew_and_non_finite_stamps() -> None:
    c = Clocks()
    m = StampMapper(lambda: c.loop, lambda: c.wall)
    assert m.from_epoch(c.wall + 5.0) == c.loop  # a camera clock ahead: new on arrival
    assert math.isnan(m.from_epoch(float("nan"))) and math.isnan(m.from_device(float("inf")))
