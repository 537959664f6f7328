"""The whole dVRK path without hardware: ``FakeDvrk`` wired to a ``sim2d`` world.

``DvrkRobot`` talks crtk to a ``SimDvrk`` exactly as it talks to a real arm; underneath, the
fake PSM's setpoint drives the simulated cable-driven instrument and its ``measured_cp`` is
the simulator's encoder pose, so the cable errors are there and nothing above the crtk calls
sees the simulator. The camera is the simulator's renderer read through the RGB-D reader
interface (``deploy.vision.rgbd.RgbdFrame``: colour, depth along the optical axis, intrinsics).

- **Frames.** The arm's PSM base frame (metres) is placed over the board by ``placement`` (a
  ``DvrkConfig``: origin, axes, heights). The ``DvrkConfig`` the adapter is given may differ
  from it by a few millimetres, as a touch-registered frame map does on a real setup; camera
  registration (``ivs-deploy register``) measures what is left (``board_to_robot``).
- **Motion.** ``move_cp`` starts a simulated move at ``move_speed_m_s``; ``servo_cp`` (the
  adapter's 200 Hz interpolation of small moves) moves the setpoint there at once, as the
  arm's 1 kHz controller does; a change of PSM z lowers or raises the tool (the nearer of the
  placement's grasp and travel heights); ``jaw.open`` / ``jaw.close`` open and close the jaws.
- **Jaw angle.** ``jaw.measured_js`` reads the commanded angle once the jaws have moved, except
  that jaws closed on a block wall stop at ``held_jaw_rad`` (the wall holds them open), as the
  real jaw's encoder shows.
- **Camera.** The simulator's camera is orthographic; it is read as a pinhole placed
  ``standoff_mm`` (20 m) above the board, whose focal length gives the same pixel scale at the
  board, so the depth's back-projection matches the picture to well under a micrometre per
  millimetre of height.
- **Time.** Everything runs on simulated time: ``SimDvrkClock`` steps the physics and the
  adapter's servo interpolation (``DvrkRobot(threaded=False)``) at ``servo_hz``.

``sim_dvrk_rig(...)`` builds the lot: the world, the connected ``DvrkRobot``, the camera and
the clock; ``deploy.rig.register.sim_dvrk_rig_for(rig)`` is what ``register`` drives on it. The
simulator is imported only here (``deploy.rig.sim._sim2d``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from deploy.core.interfaces import Pose
from deploy.rig.sim import SimColourCamera, _sim2d
from deploy.robot.dvrk import DvrkRobot
from deploy.robot.dvrk_connection import DvrkConfig, PsmMapping
from deploy.robot.fake_dvrk import FakeDvrk, FakeMoveHandle, FakePSM, Frame
from deploy.vision.rgbd import Intrinsics, RgbdFrame

#: jaw angle (rad) where jaws closed on a block wall stop
HELD_JAW_RAD = math.radians(8.0)
#: jaw angle (rad) of jaws closed on nothing
CLOSED_JAW_RAD = math.radians(-20.0)


class SimJaw:
    """``psm.jaw`` over the simulated jaws."""

    def __init__(self, owner: SimPSM) -> None:
        self._owner = owner
        self._goal = owner.open_rad if owner.world.robot.jaw_open() else CLOSED_JAW_RAD

    def _handle(self) -> FakeMoveHandle:
        robot = self._owner.world.robot
        return FakeMoveHandle(robot.is_busy, self._owner.sleep, self._owner.time)

    def _dropped(self, name: str) -> FakeMoveHandle | None:
        if not self._owner._dropped(name):
            return None
        return FakeMoveHandle(lambda: True, self._owner.sleep, self._owner.time)

    def freeze(self) -> bool:
        """The simulated jaws move as one step: nothing to freeze."""
        return False

    def open(self, angle: float = math.radians(60.0)) -> FakeMoveHandle:
        self._owner._record("jaw.open", angle)
        dropped = self._dropped("jaw.open")
        if dropped is not None:
            return dropped
        self._goal = float(angle)
        self._owner.world.robot.set_jaw(True)
        return self._handle()

    def close(self) -> FakeMoveHandle:
        self._owner._record("jaw.close")
        dropped = self._dropped("jaw.close")
        if dropped is not None:
            return dropped
        self._goal = CLOSED_JAW_RAD
        self._owner.world.robot.set_jaw(False)
        return self._handle()

    def move_jp(self, goal: Any) -> FakeMoveHandle:
        angle = float(np.asarray(goal, dtype=float).reshape(-1)[0])
        return self.open(angle) if angle > 0 else self.close()

    def _angle(self) -> float:
        w = self._owner.world
        if not w.robot.jaw_open() and w.judge.held_block() is not None:
            return HELD_JAW_RAD
        return self._goal

    def measured_js(self, extra: bool = False) -> Any:
        return self._owner._wrap_js(np.array([self._angle()]), extra)

    def setpoint_js(self, extra: bool = False) -> Any:
        return self._owner._wrap_js(np.array([self._goal]), extra)

    def measured_jp(self, extra: bool = False) -> Any:
        return self._owner._wrap(np.array([self._angle()]), extra)


class SimPSM(FakePSM):
    """A fake PSM whose state is the simulated instrument's."""

    def __init__(self, ral: Any, arm_name: str, owner: SimDvrk) -> None:
        super().__init__(ral, arm_name, owner)
        self.world = owner.world
        self.map = owner.map
        self.placement = owner.placement
        self.open_rad = math.radians(65.0)
        self._z = (
            self.placement.z_grasp_m if self.world.robot.is_down() else self.placement.z_travel_m
        )
        self.jaw = SimJaw(self)

    def _frame(self, pose: Pose) -> Frame:
        return self.map.to_psm(pose.x, pose.y, pose.roll, self._z)

    def _current(self) -> tuple[Frame, bool]:
        r = self.world.robot
        return self._frame(r.commanded_pose()), r.is_busy()

    def _readback(self) -> tuple[Frame, bool]:
        return self._current()

    def measured_cp(self, extra: bool = False) -> Any:
        self._check_data("measured_cp")
        return self._wrap(self._frame(self.world.robot.encoder_pose()), extra)

    def _apply(self, goal: Frame, speed_mm_s: float) -> None:
        pose, z = self.map.from_psm(goal)
        r, p = self.world.robot, self.placement
        down = abs(z - p.z_grasp_m) < abs(z - p.z_travel_m)
        if down != r.is_down():
            r.set_height(down)
        self._z = float(z)
        cur = r.commanded_pose()
        if max(abs(pose.x - cur.x), abs(pose.y - cur.y), abs(pose.roll - cur.roll)) > 1e-6:
            r.move_to(pose, speed=speed_mm_s)

    def move_cp(self, goal: Frame) -> FakeMoveHandle:
        self._record("move_cp", goal)
        if self._dropped("move_cp", cartesian=True):
            return FakeMoveHandle(lambda: True, self.sleep, self.time)
        self._apply(goal, 1e3 * self._owner.move_speed_m_s)
        return FakeMoveHandle(self.is_busy, self.sleep, self.time)

    def servo_cp(self, goal: Frame) -> None:
        self._record("servo_cp", goal)
        if self._dropped("servo_cp", cartesian=True):
            return
        cur, _ = self._current()
        jump = (goal.p - cur.p).Norm()
        self.max_servo_jump_m = max(self.max_servo_jump_m, jump)
        if jump > self._owner.servo_jump_limit_m:
            self.servo_jumps += 1
        self._apply(goal, self.world.config.max_speed_mm_s)


class SimDvrk(FakeDvrk):
    """``crtk`` / ``dvrk`` / ``PyKDL`` faked over ``world`` (a ``sim2d.PegWorld``)."""

    def __init__(
        self, world: Any, placement: DvrkConfig, move_speed_m_s: float = 0.015, **kw: Any
    ) -> None:
        super().__init__(
            move_speed_m_s=move_speed_m_s,
            time_fn=lambda: world.t,
            sleep_fn=lambda dt: world.step_to(world.t + dt),
            **kw,
        )
        self.world, self.placement = world, placement
        self.map = PsmMapping(placement, self.PyKDL)

    def _make_psm(self, ral: Any, arm_name: str, *args: Any, **kwargs: Any) -> SimPSM:
        psm = SimPSM(ral, arm_name, self)
        self.psms.append(psm)
        return psm


class SimRgbdCamera:
    """The simulator's camera as an RGB-D reader (``read() -> RgbdFrame``)."""

    def __init__(self, world: Any, standoff_mm: float = 20000.0) -> None:
        self.world, self.standoff_mm = world, float(standoff_mm)
        a = np.asarray(world.camera.affine, dtype=float)
        f = self.standoff_mm * math.sqrt(abs(np.linalg.det(a[:, :2])))
        h, w = world.camera.shape
        self.intrinsics = Intrinsics(f, f, w / 2.0, h / 2.0, int(w), int(h))
        self._last: tuple[int, RgbdFrame] | None = None
        self._colour = SimColourCamera(world)

    def connect(self) -> None:
        pass

    def disconnect(self) -> None:
        pass

    def read_rgb(self) -> Any:
        """The colour frame alone (no height rendered), as a 2-D capture."""
        return self._colour.read()

    def read(self) -> RgbdFrame:
        f = self.world.camera.read()
        if self._last is None or self._last[0] != f.seq:
            depth = (self.standoff_mm - f.height).astype(np.float32)
            self._last = (f.seq, RgbdFrame(f.rgb, depth, self.intrinsics, f.t, f.seq))
        return self._last[1]


class SimDvrkClock:
    """Simulated time; sleeping steps the physics and the adapter's servo interpolation."""

    def __init__(self, world: Any, robot: DvrkRobot, servo_hz: float) -> None:
        self.world, self.robot = world, robot
        self.period = 1.0 / servo_hz

    def now(self) -> float:
        return self.world.t

    def sleep_until(self, t: float) -> None:
        w = self.world
        while w.t < t - 1e-9:
            t0 = w.t
            w.step_to(min(t, t0 + self.period))
            if w.t == t0:
                w.step()
            if self.robot.psm is not None:
                self.robot.servo_step(w.t)

    def sleep(self, dt: float) -> None:
        self.sleep_until(self.world.t + dt)


@dataclass
class SimDvrkRig:
    """A simulated dVRK setup: world (ground truth, for tests only), arm, camera, clock."""

    world: Any
    fake: SimDvrk
    robot: DvrkRobot
    camera: SimRgbdCamera
    clock: SimDvrkClock


def sim_dvrk_rig(
    instrument: str = "A",
    seed: int = 0,
    camera: str | None = None,
    robot_cfg: DvrkConfig | None = None,
    frame_error_mm: tuple[float, float] = (0.0, 0.0),
    fiducial: bool = False,
) -> SimDvrkRig:
    """Build and connect a simulated dVRK. ``robot_cfg`` is what the adapter believes (the
    defaults: identity axes, origin 0); the arm really sits ``frame_error_mm`` (board mm) away
    from it. ``fiducial`` draws the registration ball on the shaft."""
    s = _sim2d()
    world = s.PegWorld(instrument, seed=seed, camera=camera, depth=True)
    if fiducial:
        from sim2d.render import Fiducial

        world.renderer.fiducial = Fiducial()
    cfg = robot_cfg or DvrkConfig()
    shift = 1e-3 * (np.asarray(cfg.axes, dtype=float) @ np.asarray(frame_error_mm, dtype=float))
    placement = replace(cfg, origin_m=tuple(float(v) for v in np.asarray(cfg.origin_m) - shift))
    # the console's first messages arrive 50 ms after the psm is made, as on a real PC
    fake = SimDvrk(world, placement, first_data_s=0.05)
    robot = DvrkRobot(cfg, modules=fake, threaded=False, time_fn=lambda: world.t)
    robot.connect()
    return SimDvrkRig(
        world, fake, robot, SimRgbdCamera(world), SimDvrkClock(world, robot, cfg.servo_hz)
    )
