"""An in-package fake of the crtk / dvrk Python API and of PyKDL's frames.

Only the lowest layer is faked, so ``deploy.robot.dvrk.DvrkRobot`` runs the same code in CI as on
the robot. The fake follows what crtk_python_client 1.2-1.4 (``crtk.ral``, ``crtk.utils``,
``crtk.wait_move_handle``), dvrk_python 2.2-2.4 (``dvrk.psm``) and the sawIntuitiveResearchKit
console do where the adapter depends on it (read from their sources; docs/DEPLOY.md, "The fake
dVRK"):

- ``crtk.ral(node_name)`` with ``check_connections``, ``spin``, ``now`` and
  ``crtk.ral.ros_version()``; on ROS 1 a ral made without ``node=`` calls ``rospy.init_node``,
  which raises when the process already has a node (the camera's), and ``shutdown()`` raises
  (crtk 1.4); on ROS 2 ``shutdown()`` is ``rclpy.shutdown()``: every node of the process stops
  (``rclpy_ok`` turns False);
- ``dvrk.psm(ral, arm_name)``: ``enable``, ``home``, ``is_enabled``, ``is_homed``; getters
  ``measured_cp``, ``setpoint_cp``, ``measured_js``, ``setpoint_js`` returning ``(value, t)`` as
  in crtk 1.4, or bare values as in 1.2 / 1.3 unless ``extra=True``. Before the first message
  (``first_data_s``) they raise (``TimeoutError`` in 1.4, ``RuntimeWarning`` before); stamps are
  0 while the arm is not homed (dVRK 2.4's mark of invalid data); the readback lags the
  commands by ``readback_lag_s``;
- ``move_cp(frame)`` interpolates the RCM arm's joints, as the console's trajectory does, so a
  long move at one height sags towards the RCM (about 12 mm over 100 mm at 100 mm from it);
  ``servo_cp(frame)`` goes there at once, preempts a move and freezes a jaw that is still
  moving. Both are dropped, logged as "dropped" and otherwise silent (the console warns only in
  its GUI) while the arm is not enabled and homed, or while the insertion joint is short of the
  cannula (``CANNULA_INSERTION_M``);
- move handles (``move_cp``, the jaw's) with ``wait()`` and ``is_busy()``, which raises
  ``RuntimeWarning`` once the handle is older than 30 s; a dropped command's handle stays busy;
- ``jaw`` with ``open(angle)``, ``close()``, ``move_jp(array)``, ``measured_js`` /
  ``setpoint_js``;
- ``PyKDL.Vector``, ``PyKDL.Rotation`` (``RotZ``, ``RPY``, ``GetRPY``, ``Inverse``, ``[i, j]``,
  products), ``PyKDL.Frame`` (``.p``, ``.M``, products, ``Inverse``).

Units are SI as in crtk (metres, radians); the PSM base frame's origin is the RCM. Every command
is logged in ``psm.log`` with what it was given (frames copied, jaw angles as passed, NaN
included), so a test can check that nothing non-finite or out of the workspace ever reached the
arm; ``servo_cp`` jumps larger than ``servo_jump_limit_m`` are counted in ``psm.servo_jumps``.
``psm.setpoint_glitch`` (a frame, or None) injects a readback fault; ``psm.power_off()`` is an
e-stop. ``FakeDvrk.realistic()`` turns the timing effects on at their measured sizes.

Use::

    fake = FakeDvrk(convention="tuple")        # or "bare"
    robot = DvrkRobot(cfg, modules=fake)        # fake.crtk, fake.dvrk, fake.PyKDL
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from types import SimpleNamespace
from typing import Any

import numpy as np

# --- PyKDL stand-in ---------------------------------------------------------------------------


class Vector:
    """PyKDL.Vector: x(), y(), z(), [i], +, -, scalar *, Norm()."""

    __slots__ = ("_v",)

    def __init__(self, x: float = 0.0, y: float = 0.0, z: float = 0.0) -> None:
        self._v = np.array([x, y, z], dtype=float)

    def x(self) -> float:
        return float(self._v[0])

    def y(self) -> float:
        return float(self._v[1])

    def z(self) -> float:
        return float(self._v[2])

    def __getitem__(self, i: int) -> float:
        return float(self._v[i])

    def __setitem__(self, i: int, value: float) -> None:
        self._v[i] = value

    def __add__(self, other: Vector) -> Vector:
        return Vector(*(self._v + other._v))

    def __sub__(self, other: Vector) -> Vector:
        return Vector(*(self._v - other._v))

    def __mul__(self, s: float) -> Vector:
        return Vector(*(self._v * float(s)))

    __rmul__ = __mul__

    def Norm(self) -> float:  # noqa: N802 - PyKDL's name
        return float(np.linalg.norm(self._v))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Vector) and bool(np.allclose(self._v, other._v))

    def __repr__(self) -> str:
        return f"[{self._v[0]:.6g}, {self._v[1]:.6g}, {self._v[2]:.6g}]"


class Rotation:
    """PyKDL.Rotation: a 3x3 rotation matrix."""

    __slots__ = ("_m",)

    def __init__(self, m: Any = None) -> None:
        self._m = np.eye(3) if m is None else np.array(m, dtype=float).reshape(3, 3)

    @staticmethod
    def RotZ(a: float) -> Rotation:  # noqa: N802
        c, s = math.cos(a), math.sin(a)
        return Rotation([[c, -s, 0], [s, c, 0], [0, 0, 1]])

    @staticmethod
    def RotX(a: float) -> Rotation:  # noqa: N802
        c, s = math.cos(a), math.sin(a)
        return Rotation([[1, 0, 0], [0, c, -s], [0, s, c]])

    @staticmethod
    def RotY(a: float) -> Rotation:  # noqa: N802
        c, s = math.cos(a), math.sin(a)
        return Rotation([[c, 0, s], [0, 1, 0], [-s, 0, c]])

    @staticmethod
    def RPY(roll: float, pitch: float, yaw: float) -> Rotation:  # noqa: N802
        """As PyKDL: rotate about X by roll, then Y by pitch, then Z by yaw (fixed axes)."""
        return Rotation.RotZ(yaw) * Rotation.RotY(pitch) * Rotation.RotX(roll)

    def GetRPY(self) -> tuple[float, float, float]:  # noqa: N802
        m = self._m
        pitch = math.atan2(-m[2, 0], math.hypot(m[0, 0], m[1, 0]))
        if abs(abs(pitch) - math.pi / 2) < 1e-9:  # gimbal lock: put it all in yaw
            return 0.0, pitch, math.atan2(-m[0, 1], m[1, 1])
        return math.atan2(m[2, 1], m[2, 2]), pitch, math.atan2(m[1, 0], m[0, 0])

    def Inverse(self) -> Rotation:  # noqa: N802
        return Rotation(self._m.T)

    def __getitem__(self, ij: tuple[int, int]) -> float:
        return float(self._m[ij])

    def __mul__(self, other: Any) -> Any:
        if isinstance(other, Rotation):
            return Rotation(self._m @ other._m)
        if isinstance(other, Vector):
            return Vector(*(self._m @ other._v))
        return NotImplemented

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Rotation) and bool(np.allclose(self._m, other._m))

    def __repr__(self) -> str:
        return f"Rotation({np.round(self._m, 6).tolist()})"


class Frame:
    """PyKDL.Frame(M, p): a rigid transform with rotation ``M`` and translation ``p``."""

    __slots__ = ("M", "p")

    def __init__(self, M: Rotation | None = None, p: Vector | None = None) -> None:  # noqa: N803
        self.M = M if M is not None else Rotation()
        self.p = p if p is not None else Vector()

    def __mul__(self, other: Any) -> Any:
        if isinstance(other, Frame):
            return Frame(self.M * other.M, self.M * other.p + self.p)
        if isinstance(other, Vector):
            return self.M * other + self.p
        return NotImplemented

    def Inverse(self) -> Frame:  # noqa: N802
        inv = self.M.Inverse()
        return Frame(inv, inv * (self.p * -1.0))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Frame) and self.M == other.M and self.p == other.p

    def __repr__(self) -> str:
        return f"Frame(p={self.p!r}, rpy={tuple(round(a, 6) for a in self.M.GetRPY())})"


def copy_frame(f: Frame) -> Frame:
    return Frame(Rotation(f.M._m.copy()), Vector(f.p[0], f.p[1], f.p[2]))


# --- crtk / dvrk stand-ins --------------------------------------------------------------------

#: the insertion (joint 3, m) below which the console refuses Cartesian control: the tool must
#: be past the cannula (sawIntuitiveResearchKit's ``PSMOutsideCannula``, 50 mm)
CANNULA_INSERTION_M = 0.050
#: insertion joint minus the tip's distance from the RCM in this fake's geometry (m): puts the
#: cannula limit at about 43 mm from the RCM, as measured on the arm
TIP_OFFSET_M = 0.007
#: how long a crtk move handle may be polled (crtk ``wait_move_handle.is_busy(timeout=30.0)``)
HANDLE_TIMEOUT_S = 30.0


class FakeROSException(Exception):
    """What ``rospy.init_node`` raises when the node was already initialised (ROS 1)."""


class FakeMoveHandle:
    """crtk's ``wait_move_handle``: ``wait(is_busy=False, timeout=30)`` and
    ``is_busy(timeout=30)``, which raises ``RuntimeWarning`` once the handle is older than
    ``timeout`` on the ral's clock (crtk 1.2 to 1.4)."""

    def __init__(
        self,
        busy: Callable[[], bool],
        sleep: Callable[[float], None],
        now: Callable[[], float] | None = None,
    ) -> None:
        self._busy = busy
        self._sleep = sleep
        self._now = now
        self.start = now() if now is not None else 0.0

    def is_busy(self, timeout: float = HANDLE_TIMEOUT_S) -> bool:
        if self._now is not None and self._now() - self.start > timeout:
            raise RuntimeWarning("is_busy() called after timeout")
        return self._busy()

    def wait(self, is_busy: bool = False, timeout: float = HANDLE_TIMEOUT_S) -> bool:
        waited = 0.0
        while self._busy() != is_busy:
            if waited >= timeout:
                return False
            self._sleep(0.001)
            waited += 0.001
        return True


class _RalClass:
    """``crtk.ral``: called to make a ral; ``crtk.ral.ros_version()`` says 1 or 2."""

    def __init__(self, owner: FakeDvrk) -> None:
        self._owner = owner

    def ros_version(self) -> int:
        return self._owner.ros_version

    def __call__(self, node_name: str, namespace: str = "", node: Any = None) -> FakeRal:
        ral = FakeRal(node_name, self._owner, node)
        self._owner.rals.append(ral)
        return ral


class FakeRal:
    """``crtk.ral``: the ROS abstraction layer. On ROS 1 a ral made without ``node`` calls
    ``rospy.init_node`` (which raises if a node exists); ``shutdown()`` raises on ROS 1 (crtk
    1.4) and, on ROS 2, shuts rclpy down for the whole process (every node stops)."""

    def __init__(self, node_name: str, owner: FakeDvrk, node: Any = None) -> None:
        self.node_name = node_name
        self._owner = owner
        self.spinning = False
        self.is_shutdown = False
        if owner.ros_version == 1 and node is None:
            owner.rospy.init_node(node_name, anonymous=True)

    def check_connections(self, timeout: float = 5.0) -> None:
        if not self._owner.connected:
            raise TimeoutError(f"ral {self.node_name}: no connection to the dVRK console")

    def spin(self) -> None:
        self.spinning = True

    def shutdown(self) -> None:
        if self._owner.ros_version == 1:
            raise RuntimeError("crtk.ral.shutdown() has been called")
        self._owner.rclpy_ok = False  # rclpy.shutdown(): every node of the process stops
        self.is_shutdown = True
        self.spinning = False

    def now(self) -> float:
        return self._owner.time()


def rcm_ik(p: np.ndarray) -> np.ndarray:
    """(outer yaw, outer pitch, distance from the RCM) of a tip position ``p`` (m) on an arm
    whose remote centre of motion is the base frame's origin, tool pointing down (-z)."""
    r = float(np.linalg.norm(p))
    if r <= 0:
        return np.zeros(3)
    return np.array([math.atan2(p[0], -p[2]), math.asin(max(-1.0, min(1.0, -p[1] / r))), r])


def rcm_fk(q: np.ndarray) -> np.ndarray:
    """The tip position of ``rcm_ik``'s joints."""
    yaw, pitch, r = q
    return r * np.array(
        [math.sin(yaw) * math.cos(pitch), -math.sin(pitch), -math.cos(yaw) * math.cos(pitch)]
    )


class _Motion:
    """A move of the setpoint from ``start`` to ``goal`` over ``duration`` s from ``t0``:
    interpolated in the RCM arm's joints (``joint_space``, what the console's ``move_cp``
    trajectory does: a straight Cartesian line bends towards the RCM) or along the straight
    line; the rotation switches at the end. A zero duration is a ``servo_cp``."""

    def __init__(
        self, start: Frame, goal: Frame, t0: float, duration: float, joint_space: bool = False
    ) -> None:
        self.start, self.goal, self.t0, self.duration = start, goal, t0, duration
        self.joint_space = joint_space
        self._q0 = rcm_ik(start.p._v) if joint_space else None
        self._q1 = rcm_ik(goal.p._v) if joint_space else None

    def at(self, t: float) -> tuple[Frame, bool]:
        if self.duration <= 0 or t >= self.t0 + self.duration:
            return copy_frame(self.goal), False
        a = max(0.0, (t - self.t0) / self.duration)
        if self._q0 is not None and self._q1 is not None:
            p = Vector(*rcm_fk(self._q0 + (self._q1 - self._q0) * a))
        else:
            p = self.start.p + (self.goal.p - self.start.p) * a
        return Frame(Rotation(self.start.M._m.copy()), p), True


class FakeJaw:
    """``psm.jaw``: one joint (the opening angle, rad); ``open`` / ``close`` / ``move_jp``
    return move handles; a ``servo_cp`` of the arm freezes a jaw that is still moving."""

    def __init__(self, owner: FakePSM) -> None:
        self._owner = owner
        self.angle = 0.0
        self._goal = 0.0
        self._t0 = 0.0
        self._from = 0.0

    def _now(self) -> tuple[float, bool]:
        t = self._owner.time()
        dur = abs(self._goal - self._from) / self._owner.jaw_speed_rad_s
        if dur <= 0 or t >= self._t0 + dur:
            return self._goal, False
        return self._from + (self._goal - self._from) * (t - self._t0) / dur, True

    def freeze(self) -> bool:
        """Stop where the jaw is (what the arm's servo_cp does to a jaw move); True if it was
        still moving."""
        angle, moving = self._now()
        if moving:
            self._from = self._goal = angle
            self._owner.frozen_jaw_moves += 1
        return moving

    def _start(self, goal: float, name: str) -> FakeMoveHandle:
        owner = self._owner
        if owner._dropped(name):
            return FakeMoveHandle(lambda: True, owner.sleep, owner.time)
        self._from, _ = self._now()
        self._goal = float(goal)
        self._t0 = owner.time()
        return FakeMoveHandle(lambda: self._now()[1], owner.sleep, owner.time)

    def open(self, angle: float = math.radians(60.0)) -> FakeMoveHandle:
        self._owner._record("jaw.open", angle)
        return self._start(angle, "jaw.open")

    def close(self) -> FakeMoveHandle:
        self._owner._record("jaw.close")
        return self._start(math.radians(-20.0), "jaw.close")  # the dVRK closes past 0 to grip

    def move_jp(self, goal: Sequence[float]) -> FakeMoveHandle:
        goal = np.asarray(goal, dtype=float).reshape(-1)
        self._owner._record("jaw.move_jp", float(goal[0]))
        return self._start(float(goal[0]), "jaw.move_jp")

    def measured_js(self, extra: bool = False) -> Any:
        self._owner._check_data("jaw/measured_js")
        a, _ = self._now()
        return self._owner._wrap_js(np.array([a]), extra)

    def setpoint_js(self, extra: bool = False) -> Any:
        self._owner._check_data("jaw/setpoint_js")
        return self._owner._wrap_js(np.array([self._goal]), extra)

    def measured_jp(self, extra: bool = False) -> Any:
        self._owner._check_data("jaw/measured_js")
        a, _ = self._now()
        return self._owner._wrap(np.array([a]), extra)


class FakePSM:
    """``dvrk.psm(ral, 'PSM1')``: a patient-side manipulator seen through crtk, behaving as
    the console and crtk 1.2-1.4 do where the adapter depends on it (module docstring)."""

    def __init__(self, ral: FakeRal, arm_name: str, owner: FakeDvrk) -> None:
        self.ral = ral
        self.name = arm_name
        self._owner = owner
        self._lock = threading.RLock()
        self.enabled = False
        self.homed = False
        self.created = owner.time()
        # The commanded setpoint's history: (time, motion); the readback lags it.
        self._history: list[tuple[float, _Motion]] = []
        self._initial = copy_frame(owner.initial_frame)
        self.jaw = FakeJaw(self)
        self.jaw_speed_rad_s = owner.jaw_speed_rad_s
        self.log: list[tuple[Any, ...]] = []
        self.servo_jumps = 0
        self.max_servo_jump_m = 0.0
        self.frozen_jaw_moves = 0
        self.measured_offset_m = np.zeros(3)  # encoder error injected by tests (none by default)
        self.setpoint_glitch: Frame | None = None  # setpoint_cp readback fault injected by tests

    # plumbing
    def time(self) -> float:
        return self._owner.time()

    def sleep(self, dt: float) -> None:
        self._owner.sleep(dt)

    def _record(self, name: str, *args: Any) -> None:
        with self._lock:
            self.log.append((name, self.time(), *args))

    def _stamp(self) -> float:
        """The message stamp: 0 while the arm is not homed (dVRK 2.4 marks invalid data so)."""
        if self._owner.zero_stamp_until_homed and not self.homed:
            return 0.0
        return self.time()

    def _check_data(self, topic: str) -> None:
        """Raise as crtk's getters do before the first message arrived: ``TimeoutError`` in
        crtk 1.4 ("tuple"), ``RuntimeWarning`` in 1.2 / 1.3 ("bare")."""
        if self.time() - self.created >= self._owner.first_data_s:
            return
        if self._owner.convention == "tuple":
            raise TimeoutError("no data received yet")
        raise RuntimeWarning(f"unable to get {topic} (/{self.name}/{topic})")

    def _wrap(self, value: Any, extra: bool) -> Any:
        t = self._stamp()
        if self._owner.convention == "tuple":
            return value, t
        return [value, t] if extra else value

    def _wrap_js(self, position: np.ndarray, extra: bool) -> Any:
        t = self._stamp()
        velocity = np.zeros_like(position)
        effort = np.zeros_like(position)
        if self._owner.convention == "tuple":
            return position, velocity, effort, t
        return [position, velocity, effort, t] if extra else [position, velocity, effort]

    def _at(self, t: float) -> tuple[Frame, bool]:
        """The commanded setpoint at time ``t`` (and whether a move_cp is running then)."""
        with self._lock:
            for t_cmd, motion in reversed(self._history):
                if t_cmd <= t:
                    return motion.at(t)
            return copy_frame(self._initial), False

    def _current(self) -> tuple[Frame, bool]:
        return self._at(self.time())

    def _readback(self) -> tuple[Frame, bool]:
        """What the setpoint topic says now: the setpoint of ``readback_lag_s`` ago."""
        return self._at(self.time() - self._owner.readback_lag_s)

    def _command(self, motion: _Motion) -> None:
        with self._lock:
            self._history.append((motion.t0, motion))
            # keep what a readback of the lag can still ask for
            horizon = self.time() - self._owner.readback_lag_s - 1.0
            while len(self._history) > 2 and self._history[1][0] < horizon:
                self._history.pop(0)

    def _insertion(self) -> float:
        return float(rcm_ik(self._current()[0].p._v)[2]) + self._owner.tip_offset_m

    def _dropped(self, name: str, cartesian: bool = False) -> bool:
        """Whether the console drops the command ``name`` (logged as "dropped"): the arm is
        not enabled and homed, or (Cartesian) the tool is not past the cannula. The console
        says so only in its GUI; a handle of a dropped command reports busy until it expires."""
        why = None
        if not (self.enabled and self.homed):
            why = "not enabled and homed"
        elif cartesian and self._insertion() < self._owner.cannula_insertion_m:
            why = "tool not inserted past the cannula"
        if why is None:
            return False
        with self._lock:
            self.log.append(("dropped", self.time(), name, why))
        return True

    # operating state
    def enable(self, timeout: float = 0.0) -> bool:
        self._record("enable", timeout)
        self.enabled = self._owner.can_enable
        return self.enabled

    def home(self, timeout: float = 0.0) -> bool:
        self._record("home", timeout)
        self.homed = self.enabled and self._owner.can_home
        return self.homed

    def power_off(self) -> None:
        """What an e-stop or a power fault does: the arm is no longer enabled."""
        self.enabled = False

    def is_enabled(self) -> bool:
        return self.enabled

    def is_homed(self) -> bool:
        return self.homed

    def is_busy(self) -> bool:
        return self._current()[1]

    # state
    def setpoint_cp(self, extra: bool = False) -> Any:
        self._check_data("setpoint_cp")
        glitch = self.setpoint_glitch
        if glitch is not None:  # a bad readback; the arm itself has not moved
            return self._wrap(copy_frame(glitch), extra)
        return self._wrap(self._readback()[0], extra)

    def measured_cp(self, extra: bool = False) -> Any:
        self._check_data("measured_cp")
        f = self._readback()[0]
        o = self.measured_offset_m
        return self._wrap(Frame(f.M, f.p + Vector(o[0], o[1], o[2])), extra)

    def setpoint_js(self, extra: bool = False) -> Any:
        """Joints (outer yaw, outer pitch rad, insertion m, then the tool's RPY standing in
        for the wrist joints)."""
        self._check_data("setpoint_js")
        f = self._readback()[0]
        q = rcm_ik(f.p._v)
        q[2] += self._owner.tip_offset_m
        return self._wrap_js(np.array([*q, *f.M.GetRPY()]), extra)

    def measured_js(self, extra: bool = False) -> Any:
        return self.setpoint_js(extra)

    # commands
    def move_cp(self, goal: Frame) -> FakeMoveHandle:
        self._record("move_cp", copy_frame(goal))
        if self._dropped("move_cp", cartesian=True):
            return FakeMoveHandle(lambda: True, self.sleep, self.time)
        with self._lock:
            start, _ = self._current()
            dist = (goal.p - start.p).Norm()
            self._command(
                _Motion(
                    start,
                    copy_frame(goal),
                    self.time(),
                    dist / self._owner.move_speed_m_s,
                    joint_space=self._owner.joint_space_moves,
                )
            )
        return FakeMoveHandle(self.is_busy, self.sleep, self.time)

    def servo_cp(self, goal: Frame) -> None:
        self._record("servo_cp", copy_frame(goal))
        if self._dropped("servo_cp", cartesian=True):
            return
        with self._lock:
            current, _ = self._current()
            jump = (goal.p - current.p).Norm()
            self.max_servo_jump_m = max(self.max_servo_jump_m, jump)
            if jump > self._owner.servo_jump_limit_m:
                self.servo_jumps += 1
            # a servo command preempts a running move, as on the arm, and freezes the jaw
            self._command(_Motion(current, copy_frame(goal), self.time(), 0.0))
        self.jaw.freeze()

    def teleop_to(self, goal: Frame) -> None:
        """The console's teleoperation puts the setpoint at ``goal`` (not a command of ours:
        nothing is logged)."""
        with self._lock:
            current, _ = self._current()
            self._command(_Motion(current, copy_frame(goal), self.time(), 0.0))

    def commands(self, name: str) -> list[tuple[Any, ...]]:
        """The logged commands called ``name`` (e.g. "move_cp", "servo_cp", "jaw.open",
        "dropped")."""
        with self._lock:
            return [entry for entry in self.log if entry[0] == name]


class FakeRospy:
    """The part of ``rospy`` the adapter and the camera readers touch: ``init_node`` (once
    per process) and ``core.is_initialized()``."""

    def __init__(self) -> None:
        self.node: str | None = None
        self.core = SimpleNamespace(is_initialized=lambda: self.node is not None)

    def init_node(self, name: str, anonymous: bool = False, **kwargs: Any) -> None:
        if self.node is not None:
            raise FakeROSException(
                f"rospy.init_node() has already been called with different arguments "
                f"({self.node!r}, now {name!r})"
            )
        self.node = name


class FakeDvrk:
    """The modules the adapter imports, faked: ``.crtk``, ``.dvrk``, ``.PyKDL`` (and
    ``.rospy`` on ROS 1).

    Args:
        convention: "tuple" (crtk 1.4: every getter returns ``(value, t)``, raises
            ``TimeoutError`` without data) or "bare" (crtk 1.2 / 1.3 and older ROS 2 forks:
            the value, or ``[value, t]`` with ``extra=True``; ``RuntimeWarning`` without data).
        initial_frame: the PSM setpoint at start (metres, PSM base frame, whose origin is the
            RCM).
        move_speed_m_s: speed of ``move_cp`` trajectories.
        servo_jump_limit_m: a ``servo_cp`` farther than this from the setpoint counts as a jump.
        time_fn, sleep_fn: the fake's clock (``time.monotonic`` / ``time.sleep`` by default).
        connected, can_enable, can_home: make the connection steps fail on purpose.
        ros_version: 1 (rospy; ``ral.shutdown()`` raises) or 2 (rclpy; ``ral.shutdown()``
            stops every node of the process: ``rclpy_ok`` turns False).
        first_data_s: how long after the psm is made its first messages arrive (getters raise
            before).
        readback_lag_s: how far the setpoint / measured topics lag the commands.
        joint_space_moves: ``move_cp`` interpolates the RCM arm's joints (the console's
            trajectory generator), so a long move at fixed height sags towards the RCM.
        zero_stamp_until_homed: stamps are 0 while the arm is not homed (dVRK 2.4: invalid).
        cannula_insertion_m, tip_offset_m: the console refuses Cartesian commands while the
            insertion joint is below ``cannula_insertion_m``; insertion = the tip's distance
            from the RCM + ``tip_offset_m``.
    """

    def __init__(
        self,
        convention: str = "tuple",
        initial_frame: Frame | None = None,
        move_speed_m_s: float = 0.05,
        servo_jump_limit_m: float = 0.5e-3,
        jaw_speed_rad_s: float = 4.0,
        time_fn: Callable[[], float] = time.monotonic,
        sleep_fn: Callable[[float], None] = time.sleep,
        connected: bool = True,
        can_enable: bool = True,
        can_home: bool = True,
        ros_version: int = 2,
        first_data_s: float = 0.0,
        readback_lag_s: float = 0.0,
        joint_space_moves: bool = True,
        zero_stamp_until_homed: bool = True,
        cannula_insertion_m: float = CANNULA_INSERTION_M,
        tip_offset_m: float = TIP_OFFSET_M,
    ) -> None:
        if convention not in ("tuple", "bare"):
            raise ValueError("convention must be 'tuple' or 'bare'")
        if ros_version not in (1, 2):
            raise ValueError("ros_version must be 1 or 2")
        self.convention = convention
        self.initial_frame = initial_frame or Frame(
            Rotation.RPY(math.pi, 0.0, 0.0), Vector(0.0, 0.0, -0.1)
        )
        self.move_speed_m_s = move_speed_m_s
        self.servo_jump_limit_m = servo_jump_limit_m
        self.jaw_speed_rad_s = jaw_speed_rad_s
        self.time = time_fn
        self.sleep = sleep_fn
        self.connected = connected
        self.can_enable = can_enable
        self.can_home = can_home
        self.ros_version = ros_version
        self.first_data_s = float(first_data_s)
        self.readback_lag_s = float(readback_lag_s)
        self.joint_space_moves = bool(joint_space_moves)
        self.zero_stamp_until_homed = bool(zero_stamp_until_homed)
        self.cannula_insertion_m = float(cannula_insertion_m)
        self.tip_offset_m = float(tip_offset_m)
        self.rclpy_ok = True  # False once something shut rclpy down (ROS 2)
        self.rals: list[FakeRal] = []
        self.psms: list[FakePSM] = []
        self.crtk = SimpleNamespace(ral=_RalClass(self), __name__="crtk (fake)")
        self.dvrk = SimpleNamespace(psm=self._make_psm, __name__="dvrk (fake)")
        self.PyKDL = SimpleNamespace(
            Frame=Frame, Vector=Vector, Rotation=Rotation, __name__="PyKDL (fake)"
        )
        self.rospy = FakeRospy()

    @classmethod
    def realistic(cls, **kw: Any) -> FakeDvrk:
        """The fake with every first-session behaviour at its measured size: first messages
        after 50 ms, readbacks 5 ms behind the commands (the console's ROS publishing)."""
        kw.setdefault("first_data_s", 0.05)
        kw.setdefault("readback_lag_s", 0.005)
        return cls(**kw)

    def _make_psm(self, ral: FakeRal, arm_name: str, *args: Any, **kwargs: Any) -> FakePSM:
        psm = FakePSM(ral, arm_name, self)
        self.psms.append(psm)
        return psm

    @property
    def psm(self) -> FakePSM:
        """The (last) PSM created."""
        if not self.psms:
            raise RuntimeError("no psm created yet")
        return self.psms[-1]
