"""A trial on the robot through the camera: perception in the robot frame, and a referee.

The simulator's trial runner gets poses in the robot frame and asks its judge whether a pick or
a place worked. On the dVRK both come from the camera and the arm:

- ``RobotFramePerceiver`` runs ``deploy.vision.perception`` (``VisionPerceiver``: the board frame,
  block ids tracked) and maps pegs and blocks into the robot frame through a registration's
  ``board_to_robot`` (positions through the affine, yaw through its linear part), which is
  what the coarse planner and the servo's crop centres (the registration's ``robot_to_px``)
  take. A refused frame raises ``PerceptionError``: the trial runner stops, nothing moves.
- ``VisionReferee``: a pick worked if the jaws did not close past ``held_jaw_rad`` (a block
  wall between them holds them open) and the block is not seen back on a peg; a place worked
  if the next frame shows the block seated on the target peg (a peg hidden under the tool
  counts as not seen: a place is never scored on a guess).

See docs/DEPLOY.md, "Trials on the dVRK".
"""

from __future__ import annotations

import logging
import math
from dataclasses import replace
from typing import Any

import numpy as np

from deploy.vision.perception import VisionObservation

log = logging.getLogger(__name__)


def map_pose(affine: np.ndarray, x: float, y: float, yaw: float) -> tuple[float, float, float]:
    """A planar pose through a 2x3 affine: position mapped, yaw along the mapped direction."""
    a = np.asarray(affine, dtype=float)
    p = a[:, :2] @ np.array([x, y]) + a[:, 2]
    d = a[:, :2] @ np.array([math.cos(yaw), math.sin(yaw)])
    return float(p[0]), float(p[1]), math.atan2(float(d[1]), float(d[0]))


class RobotFramePerceiver:
    """``perceive()`` in the robot frame: a board-frame perceiver mapped by ``board_to_robot``."""

    def __init__(self, perceiver: Any, board_to_robot: np.ndarray) -> None:
        self.perceiver = perceiver
        self.board_to_robot = np.asarray(board_to_robot, dtype=float)
        if self.board_to_robot.shape != (2, 3) or not np.isfinite(self.board_to_robot).all():
            raise ValueError("board_to_robot must be a finite 2x3 affine")

    def __call__(self) -> VisionObservation:
        obs = self.perceiver()
        a = self.board_to_robot
        pegs = obs.pegs @ a[:, :2].T + a[:, 2]
        blocks = []
        for b in obs.blocks:
            x, y, yaw = map_pose(a, b.x, b.y, b.yaw)
            blocks.append(replace(b, x=x, y=y, yaw=yaw))
        return VisionObservation(pegs, blocks, obs.fit, obs.occluded_pegs)


class VisionReferee:
    """Pick and place outcomes from the camera and the jaw (``Referee`` of ``deploy.trials.trial``)."""

    def __init__(self, perceive: Any, robot: Any, held_jaw_rad: float = 0.0) -> None:
        self.perceive, self.robot, self.held_jaw_rad = perceive, robot, float(held_jaw_rad)

    def pick_succeeded(self, block_id: int) -> bool:
        jaw = getattr(self.robot, "jaw_angle", None)
        if jaw is not None and jaw() < self.held_jaw_rad:
            log.info("pick of block %d: the jaws closed on nothing", block_id)
            return False
        seen = [b for b in self.perceive().blocks if b.block_id == block_id and not b.stale]
        if seen:
            log.info("pick of block %d: it is still on peg %s", block_id, seen[0].peg_id)
        return not seen

    def place_succeeded(self, block_id: int, peg_id: int) -> bool:
        obs = self.perceive()
        return any(
            b.block_id == block_id and b.peg_id == peg_id and not b.stale for b in obs.blocks
        )


def vision_trial_parts(
    camera: Any, registration: Any, clock: Any, robot: Any, held_jaw_rad: float = 0.0
) -> tuple[RobotFramePerceiver, VisionReferee]:
    """Perception in the robot frame and the referee, from a camera giving height frames and
    a registration with a board frame (``board_to_px`` the layout prior, ``board_to_robot``)."""
    from deploy.vision.perception import VisionPerceiver

    if registration.board_to_px is None or registration.board_to_robot is None:
        raise ValueError(
            "the registration has no board frame (board_to_px, board_to_robot): register with "
            "a height image"
        )
    perceiver = VisionPerceiver(camera, registration.board_to_px, clock)
    perceive = RobotFramePerceiver(perceiver, registration.board_to_robot)
    return perceive, VisionReferee(perceive, robot, held_jaw_rad)
