"""Structural interfaces for what varies between the simulator and the real robot.

The simulator (``sim2d``) satisfies these protocols without importing them; the dVRK adapter
satisfies them through crtk. Units: millimetres, radians, seconds. Poses are in the robot base
frame, which the camera's world->pixel mapping also refers to.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Pose:
    """A planar tool pose: position (mm) and roll of the jaws about the vertical (rad)."""

    x: float
    y: float
    roll: float = 0.0

    def xy(self) -> np.ndarray:
        return np.array([self.x, self.y], dtype=float)


@dataclass(frozen=True)
class Frame:
    """One camera frame. ``t`` is on the same clock the control loop runs on.

    The servo holds this contract (deploy/policy/servo.py): ``rgb`` keeps the shape it had at
    start-up (another shape or dtype is a fault); a non-finite ``t`` or ``seq``, a repeated
    ``seq`` or an image bit-identical to the last one (a live sensor never repeats its noise)
    is a stale frame."""

    rgb: np.ndarray  # uint8 (H, W, 3)
    t: float  # capture time (s), finite
    seq: int  # increasing frame counter; a repeated seq means a stale frame


@runtime_checkable
class Robot(Protocol):
    """A cable-driven arm seen through its encoders.

    Motion calls are non-blocking: they set a target and return what was actually applied after
    clipping to the workspace. ``is_busy`` tells whether the last motion is still running.
    """

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def move_to(self, pose: Pose, speed: float | None = None) -> Pose:
        """Start a Cartesian move of the setpoint to ``pose`` (speed in mm/s; None = default)."""
        ...

    def set_height(self, down: bool) -> None:
        """Lower the tool to grasp height (True) or raise it to travel height (False)."""
        ...

    def set_jaw(self, open: bool) -> None: ...

    def hold(self) -> None:
        """Stop all motion where the setpoint is now."""
        ...

    def is_busy(self) -> bool: ...

    def commanded_pose(self) -> Pose:
        """The setpoint (what we asked for). Corrections are relative to this."""
        ...

    def encoder_pose(self) -> Pose:
        """Forward kinematics from the motor encoders (does not see cable errors)."""
        ...

    def jaw_open(self) -> bool: ...

    def is_down(self) -> bool: ...


@runtime_checkable
class Camera(Protocol):
    """A top-down RGB camera with a known world->pixel mapping."""

    def read(self) -> Frame:
        """Return the newest frame (never blocks longer than one frame period)."""
        ...

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """Map (..., 2) robot-frame mm to (..., 2) pixel (u, v) = (column, row)."""
        ...


@runtime_checkable
class Clock(Protocol):
    """Time source for pacing. Wall time on a robot; simulated time in the simulator."""

    def now(self) -> float: ...

    def sleep_until(self, t: float) -> None: ...
