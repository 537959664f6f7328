"""The cable-driven instrument: a setpoint interpolator, static cable effects and a pymunk chain.

Chain (top-down, x-y only):

    setpoint --static map--> motor (kinematic) --SlideJoint(0..r)--> node --DampedSpring(k)--> tip
                                                                             tip --PivotJoint(F)-- static

- The *setpoint* is what the controller commanded, interpolated along a minimum-jerk path; the
  encoders report it (forward kinematics from the motors does not see the cables).
- The *static map* adds the effects that depend only on where the arm is: a fixed offset, an
  offset that turns with the tool's roll, a gain error about a reference point (cable stretch,
  optionally with a small rotation, ``skew_deg``), and a small random error per move.
- The *node* hangs on the motor through a slide joint of max length r: the dead band (backlash).
- The *tip* hangs on the node through a spring (cable compliance) and is held by Coulomb friction
  (a pivot joint to the static body with ``max_bias = 0`` and ``max_force = F``, pymunk's tank
  trick). Once settled the tip lags the motor by r + F/k along the last motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymunk

from .profile import InstrumentProfile

PHYSICS_HZ = 500.0
TIP_MASS = 1.0
NODE_MASS = 0.05
DAMPING_RATIO = 1.0


def min_jerk(tau: float) -> float:
    """Minimum-jerk progress s(tau) for tau in [0, 1]."""
    tau = min(max(tau, 0.0), 1.0)
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)


@dataclass
class Segment:
    """One commanded motion of the setpoint: start -> goal over ``duration`` seconds."""

    start: np.ndarray  # (x, y, roll)
    goal: np.ndarray
    t0: float
    duration: float
    noise_start: np.ndarray
    noise_goal: np.ndarray

    def progress(self, t: float) -> float:
        if self.duration <= 0:
            return 1.0
        return min_jerk((t - self.t0) / self.duration)

    def done(self, t: float) -> bool:
        return t >= self.t0 + self.duration


class Instrument:
    """Setpoint, static cable effects and the pymunk chain of one instrument."""

    def __init__(
        self, profile: InstrumentProfile, rng: np.random.Generator, pose: tuple[float, float, float]
    ) -> None:
        self.profile = profile
        self.rng = rng
        self.dt = 1.0 / PHYSICS_HZ
        k = profile.cable_stiffness
        self.space = pymunk.Space()
        self.space.iterations = 20
        self.motor = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.node = pymunk.Body(NODE_MASS, math.inf)
        self.tip = pymunk.Body(TIP_MASS, math.inf)
        # A slide joint of max length 0 is a pin: the ideal instrument has no dead band.
        self.dead_band = pymunk.SlideJoint(
            self.motor, self.node, (0, 0), (0, 0), 0.0, profile.dead_band_mm
        )
        self.cable = pymunk.DampedSpring(
            self.node,
            self.tip,
            (0, 0),
            (0, 0),
            0.0,
            k * TIP_MASS,
            2.0 * DAMPING_RATIO * math.sqrt(k * TIP_MASS) * TIP_MASS,
        )
        self.friction = pymunk.PivotJoint(self.space.static_body, self.tip, (0, 0), (0, 0))
        self.friction.max_bias = 0.0
        self.friction.max_force = profile.friction_lag_mm * k * TIP_MASS
        self.space.add(self.motor, self.node, self.tip, self.dead_band, self.cable, self.friction)
        # Backlash lives in the joints, so in the board frame it can be stronger along one axis:
        # the chain runs in a frame scaled by ``lag_cross_ratio`` across ``lag_axis_deg``.
        a = math.radians(profile.lag_axis_deg)
        rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        self._to_board = rot @ np.diag([1.0, profile.lag_cross_ratio]) @ rot.T
        self._to_phys = np.linalg.inv(self._to_board)
        self._iso = profile.lag_cross_ratio == 1.0
        # A small rotation of the workspace about the stretch reference (base registration).
        b = math.radians(profile.skew_deg)
        skew = np.array([[math.cos(b), -math.sin(b)], [math.sin(b), math.cos(b)]])
        self._gain = None if b == 0.0 else (1.0 + profile.stretch) * skew - np.eye(2)
        self.noise = np.zeros(2)
        self.segment: Segment | None = None
        self.setpoint = np.array(pose, dtype=float)
        self.teleport(pose)

    # --- static cable effects -------------------------------------------------------------
    def static_map(self, setpoint: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """Where the motor puts the tip for a setpoint (x, y, roll), before dynamics."""
        p = self.profile
        xy = setpoint[:2]
        ref = np.asarray(p.stretch_ref_mm)
        phase = setpoint[2] + math.radians(p.roll_offset_phase_deg)
        roll_off = p.roll_offset_mm * np.array([math.cos(phase), math.sin(phase)])
        # Gain error about the reference: (1 + stretch) R(skew) - I (just stretch without skew).
        gain = p.stretch * (xy - ref) if self._gain is None else self._gain @ (xy - ref)
        return xy + np.asarray(p.static_offset_mm) + roll_off + gain + noise

    # --- commands -----------------------------------------------------------------------------
    def teleport(self, pose: tuple[float, float, float]) -> None:
        """Put the arm at ``pose`` at rest, settled (no motion history). For scene setup only."""
        self.setpoint = np.array(pose, dtype=float)
        self.segment = None
        target = self.to_physics(self.static_map(self.setpoint, self.noise))
        for body in (self.motor, self.node, self.tip):
            body.position = (float(target[0]), float(target[1]))
            body.velocity = (0.0, 0.0)

    def move(
        self, goal: tuple[float, float, float], speed: float, roll_speed: float, t: float
    ) -> None:
        """Start a min-jerk move of the setpoint from where it is now to ``goal``."""
        start = self.setpoint.copy()
        goal_a = np.array(goal, dtype=float)
        dist = float(np.linalg.norm(goal_a[:2] - start[:2]))
        droll = abs(goal_a[2] - start[2])
        # A min-jerk profile peaks at 1.875x its mean speed; size it so the mean is ``speed``.
        duration = max(dist / speed, droll / roll_speed, 0.0)
        weight = min(1.0, dist / self.profile.noise_len_mm)
        noise_goal = (
            self.noise + weight * (self.rng.normal(0.0, self.profile.noise_mm, 2) - self.noise)
            if self.profile.noise_mm > 0
            else np.zeros(2)
        )
        self.segment = Segment(start, goal_a, t, duration, self.noise.copy(), noise_goal)

    def hold(self) -> None:
        """Stop the setpoint where it is."""
        self.segment = None

    def busy(self, t: float) -> bool:
        return self.segment is not None and not self.segment.done(t)

    # --- physics ------------------------------------------------------------------------------
    def step(self, t: float) -> None:
        """Advance one physics step ending at time ``t``."""
        seg = self.segment
        if seg is not None:
            s = seg.progress(t)
            self.setpoint = seg.start + (seg.goal - seg.start) * s
            self.noise = seg.noise_start + (seg.noise_goal - seg.noise_start) * s
            if seg.done(t):
                self.setpoint = seg.goal.copy()
                self.noise = seg.noise_goal.copy()
                self.segment = None
        target = self.to_physics(self.static_map(self.setpoint, self.noise))
        mp = self.motor.position
        self.motor.velocity = ((target[0] - mp.x) / self.dt, (target[1] - mp.y) / self.dt)
        self.space.step(self.dt)

    def tip_xy(self) -> np.ndarray:
        p = self.tip.position
        return self.to_board(np.array([p.x, p.y]))

    def motor_xy(self) -> np.ndarray:
        p = self.motor.position
        return self.to_board(np.array([p.x, p.y]))

    # --- joint-space anisotropy ---------------------------------------------------------------
    def to_physics(self, xy: np.ndarray) -> np.ndarray:
        """Board frame -> the chain's frame, where the dead band and friction are isotropic."""
        return xy if self._iso else self._to_phys @ xy

    def to_board(self, xy: np.ndarray) -> np.ndarray:
        return xy if self._iso else self._to_board @ xy
