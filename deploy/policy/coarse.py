"""The coarse open-loop policy: plans picks and places from perceived poses and tracks them
through the encoders only.

Each subtask is approach (open loop) -> optional correction (the visual servo, injected) ->
completion (open loop). Nothing here sees the true tip: on an instrument with cable errors the
approach ends a few millimetres off, which is what the correction phase is for.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from deploy.core.interfaces import Clock, Pose, Robot
from deploy.core.kit import GRASP_RADIUS_MM, N_WALLS, PEGS_MM  # noqa: F401


@dataclass(frozen=True)
class CoarseConfig:
    """Speeds and waits of the coarse policy."""

    travel_speed_mm_s: float = 15.0  # mean speed of long moves
    settle_s: float = 0.10  # pause after a move before the next phase
    poll_s: float = 0.01  # how often to poll the robot while waiting
    move_timeout_s: float = 15.0  # a move that takes longer is a fault (robot held)
    preferred_roll: float = 0.0  # among the three walls, grasp the one whose roll is closest


class MotionTimeout(RuntimeError):
    """The robot did not finish a motion in time; it was told to hold."""


@dataclass(frozen=True)
class PickPlan:
    block_id: int
    grasp_xy: np.ndarray  # where the jaws close (perceived)
    roll: float
    offset_xy: np.ndarray  # grasp point minus block centre (perceived), carried to the place


def wrap_half_turn(a: float) -> float:
    return (a + math.pi / 2) % math.pi - math.pi / 2


def plan_pick(
    block_id: int, x: float, y: float, yaw: float, preferred_roll: float = 0.0
) -> PickPlan:
    """Choose the wall whose jaw roll is closest to ``preferred_roll``."""
    best = None
    for i in range(N_WALLS):
        normal = yaw - math.pi / 2 + i * 2 * math.pi / 3
        roll = wrap_half_turn(normal)
        cost = abs(wrap_half_turn(roll - preferred_roll))
        if best is None or cost < best[0]:
            off = GRASP_RADIUS_MM * np.array([math.cos(normal), math.sin(normal)])
            best = (cost, roll, off)
    _, roll, off = best
    return PickPlan(block_id, np.array([x, y]) + off, roll, off)


Compensator = Callable[[Pose], Pose]


class CoarsePolicy:
    """Open-loop motions tracked through the encoders."""

    def __init__(
        self,
        robot: Robot,
        clock: Clock,
        cfg: CoarseConfig | None = None,
        compensate: Compensator | None = None,
    ) -> None:
        self.robot = robot
        self.clock = clock
        self.cfg = cfg or CoarseConfig()
        # CAL: maps where we want the tip to a command that should put it there.
        self.compensate = compensate
        self.last_target: Pose | None = None  # where the last move wanted the tip

    def wait_idle(self) -> None:
        deadline = self.clock.now() + self.cfg.move_timeout_s
        while self.robot.is_busy():
            if self.clock.now() > deadline:
                self.robot.hold()
                raise MotionTimeout(f"motion did not finish within {self.cfg.move_timeout_s} s")
            self.clock.sleep_until(self.clock.now() + self.cfg.poll_s)

    def settle(self) -> None:
        self.clock.sleep_until(self.clock.now() + self.cfg.settle_s)

    def goto(self, target: Pose, speed: float | None = None) -> Pose:
        """Move (compensated if calibrated) and wait. Returns the commanded pose."""
        self.last_target = target
        cmd = self.compensate(target) if self.compensate else target
        applied = self.robot.move_to(cmd, speed or self.cfg.travel_speed_mm_s)
        self.wait_idle()
        return applied

    # --- pick ---------------------------------------------------------------------------------
    def approach_pick(self, plan: PickPlan) -> None:
        """Travel height, jaws open, above the grasp point with the jaws across the wall."""
        if self.robot.is_down():
            self.robot.set_height(False)
            self.wait_idle()
        if not self.robot.jaw_open():
            self.robot.set_jaw(True)
        self.goto(Pose(float(plan.grasp_xy[0]), float(plan.grasp_xy[1]), plan.roll))
        self.settle()

    def complete_pick(self) -> None:
        """The predefined grasp motion from wherever the tool is now: descend, close, lift."""
        self.robot.set_height(True)
        self.wait_idle()
        self.robot.set_jaw(False)
        self.wait_idle()
        self.robot.set_height(False)
        self.wait_idle()

    def abandon_pick(self) -> None:
        """After a missed grasp: open the jaws (at travel height)."""
        self.robot.set_jaw(True)
        self.wait_idle()

    # --- place --------------------------------------------------------------------------------
    def approach_place(self, plan: PickPlan, peg_xy: np.ndarray) -> None:
        """Carry the block so that (by the plan) its hole is above the peg."""
        target = np.asarray(peg_xy, dtype=float) + plan.offset_xy
        self.goto(Pose(float(target[0]), float(target[1]), plan.roll))
        self.settle()

    def complete_place(self) -> None:
        """Open the jaws: the block drops onto the peg."""
        self.robot.set_jaw(True)
        self.wait_idle()
