"""An in-package fake of the crtk / dvrk Python API and of PyKDL's frames.

Only the lowest layer is faked, so ``deploy.robot.dvrk.DvrkRobot`` runs the same code in CI as on the
robot. The fake mimics what the adapter relies on:

- ``crtk.ral(node_name)`` with ``check_connections(timeout)``, ``spin()``, ``shutdown()``;
- ``dvrk.psm(ral, arm_name)`` with ``enable(timeout)``, ``home(timeout)``, ``measured_cp``,
  ``setpoint_cp``, ``measured_js``, ``setpoint_js`` (returning ``(value, t)`` tuples as in crtk
  1.4, or bare values as in older ROS 2 forks unless ``extra=True``), ``move_cp(frame)`` returning
  a handle with ``wait()`` / ``is_busy()``, ``servo_cp(frame)``, and ``jaw`` with ``open(angle)``,
  ``close()``, ``move_jp(array)``, ``measured_js`` / ``setpoint_js``;
- ``PyKDL.Vector``, ``PyKDL.Rotation`` (``RotZ``, ``RPY``, ``GetRPY``, ``Inverse``, ``[i, j]``,
  products), ``PyKDL.Frame`` (``.p``, ``.M``, products, ``Inverse``).

Units are SI as in crtk (metres, radians). ``move_cp`` interpolates the setpoint at
``move_speed_m_s`` on a time function (``time.monotonic`` unless injected), so busy/non-busy and
"the robot keeps moving" behave as on the real arm. Every command is logged in ``psm.log`` and
``servo_cp`` jumps larger than ``servo_jump_limit_m`` are counted in ``psm.servo_jumps`` (a real
arm would fault on an unreachable servo setpoint).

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


class FakeMoveHandle:
    """What crtk's ``move_cp`` / jaw moves return: ``wait(is_busy=False, timeout=30)`` and
    ``is_busy()``."""

    def __init__(self, busy: Callable[[], bool], sleep: Callable[[float], None]) -> None:
        self._busy = busy
        self._sleep = sleep

    def is_busy(self) -> bool:
        return self._busy()

    def wait(self, is_busy: bool = False, timeout: float = 30.0) -> bool:
        waited = 0.0
        while self._busy() != is_busy:
            if waited >= timeout:
                return False
            self._sleep(0.001)
            waited += 0.001
        return True


class FakeRal:
    """``crtk.ral``: the ROS abstraction layer."""

    def __init__(self, node_name: str, owner: FakeDvrk) -> None:
        self.node_name = node_name
        self._owner = owner
        self.spinning = False
        self.is_shutdown = False

    def check_connections(self, timeout: float = 5.0) -> None:
        if not self._owner.connected:
            raise TimeoutError(f"ral {self.node_name}: no connection to the dVRK console")

    def spin(self) -> None:
        self.spinning = True

    def shutdown(self) -> None:
        self.is_shutdown = True
        self.spinning = False

    def now(self) -> float:
        return self._owner.time()


class _Motion:
    """A linear Cartesian interpolation of a frame's position (rotation switches at the end)."""

    def __init__(self, start: Frame, goal: Frame, t0: float, duration: float) -> None:
        self.start, self.goal, self.t0, self.duration = start, goal, t0, duration

    def at(self, t: float) -> tuple[Frame, bool]:
        if self.duration <= 0 or t >= self.t0 + self.duration:
            return copy_frame(self.goal), False
        a = max(0.0, (t - self.t0) / self.duration)
        p = self.start.p + (self.goal.p - self.start.p) * a
        return Frame(Rotation(self.goal.M._m.copy()), p), True


class FakeJaw:
    """``psm.jaw``: one joint (the opening angle, rad)."""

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

    def _start(self, goal: float) -> FakeMoveHandle:
        self._from, _ = self._now()
        self._goal = float(goal)
        self._t0 = self._owner.time()
        return FakeMoveHandle(lambda: self._now()[1], self._owner.sleep)

    def open(self, angle: float = math.radians(60.0)) -> FakeMoveHandle:
        self._owner._record("jaw.open", angle)
        return self._start(angle)

    def close(self) -> FakeMoveHandle:
        self._owner._record("jaw.close")
        return self._start(math.radians(-20.0))  # the dVRK closes past 0 to grip

    def move_jp(self, goal: Sequence[float]) -> FakeMoveHandle:
        goal = np.asarray(goal, dtype=float).reshape(-1)
        self._owner._record("jaw.move_jp", float(goal[0]))
        return self._start(float(goal[0]))

    def measured_js(self, extra: bool = False) -> Any:
        a, _ = self._now()
        return self._owner._wrap_js(np.array([a]), extra)

    def setpoint_js(self, extra: bool = False) -> Any:
        return self._owner._wrap_js(np.array([self._goal]), extra)

    def measured_jp(self, extra: bool = False) -> Any:
        a, _ = self._now()
        return self._owner._wrap(np.array([a]), extra)


class FakePSM:
    """``dvrk.psm(ral, 'PSM1')``: a patient-side manipulator seen through crtk."""

    def __init__(self, ral: FakeRal, arm_name: str, owner: FakeDvrk) -> None:
        self.ral = ral
        self.name = arm_name
        self._owner = owner
        self._lock = threading.RLock()
        self.enabled = False
        self.homed = False
        self._motion: _Motion | None = None
        self._setpoint = copy_frame(owner.initial_frame)
        self.jaw = FakeJaw(self)
        self.jaw_speed_rad_s = owner.jaw_speed_rad_s
        self.log: list[tuple[Any, ...]] = []
        self.servo_jumps = 0
        self.max_servo_jump_m = 0.0
        self.measured_offset_m = np.zeros(3)  # encoder error injected by tests (none by default)

    # plumbing
    def time(self) -> float:
        return self._owner.time()

    def sleep(self, dt: float) -> None:
        self._owner.sleep(dt)

    def _record(self, name: str, *args: Any) -> None:
        with self._lock:
            self.log.append((name, self.time(), *args))

    def _wrap(self, value: Any, extra: bool) -> Any:
        t = self.time()
        if self._owner.convention == "tuple":
            return value, t
        return [value, t] if extra else value

    def _wrap_js(self, position: np.ndarray, extra: bool) -> Any:
        t = self.time()
        velocity = np.zeros_like(position)
        effort = np.zeros_like(position)
        if self._owner.convention == "tuple":
            return position, velocity, effort, t
        return [position, velocity, effort, t] if extra else [position, velocity, effort]

    def _current(self) -> tuple[Frame, bool]:
        with self._lock:
            if self._motion is None:
                return copy_frame(self._setpoint), False
            frame, busy = self._motion.at(self.time())
            if not busy:
                self._setpoint = frame
                self._motion = None
            return frame, busy

    def _require_ready(self, what: str) -> None:
        if not (self.enabled and self.homed):
            raise RuntimeError(f"{self.name}: {what} while not enabled and homed")

    # operating state
    def enable(self, timeout: float = 0.0) -> bool:
        self._record("enable", timeout)
        self.enabled = self._owner.can_enable
        return self.enabled

    def home(self, timeout: float = 0.0) -> bool:
        self._record("home", timeout)
        self.homed = self.enabled and self._owner.can_home
        return self.homed

    def is_enabled(self) -> bool:
        return self.enabled

    def is_homed(self) -> bool:
        return self.homed

    def is_busy(self) -> bool:
        return self._current()[1]

    # state
    def setpoint_cp(self, extra: bool = False) -> Any:
        return self._wrap(self._current()[0], extra)

    def measured_cp(self, extra: bool = False) -> Any:
        f = self._current()[0]
        o = self.measured_offset_m
        return self._wrap(Frame(f.M, f.p + Vector(o[0], o[1], o[2])), extra)

    def setpoint_js(self, extra: bool = False) -> Any:
        f = self._current()[0]
        return self._wrap_js(np.array([f.p[0], f.p[1], f.p[2], *f.M.GetRPY()]), extra)

    def measured_js(self, extra: bool = False) -> Any:
        return self.setpoint_js(extra)

    # commands
    def move_cp(self, goal: Frame) -> FakeMoveHandle:
        self._require_ready("move_cp")
        self._record("move_cp", copy_frame(goal))
        with self._lock:
            start, _ = self._current()
            dist = (goal.p - start.p).Norm()
            self._motion = _Motion(
                start, copy_frame(goal), self.time(), dist / self._owner.move_speed_m_s
            )
        return FakeMoveHandle(self.is_busy, self.sleep)

    def servo_cp(self, goal: Frame) -> None:
        self._require_ready("servo_cp")
        self._record("servo_cp", copy_frame(goal))
        with self._lock:
            current, _ = self._current()
            jump = (goal.p - current.p).Norm()
            self.max_servo_jump_m = max(self.max_servo_jump_m, jump)
            if jump > self._owner.servo_jump_limit_m:
                self.servo_jumps += 1
            self._motion = None  # a servo command preempts a running move, as on the arm
            self._setpoint = copy_frame(goal)

    def commands(self, name: str) -> list[tuple[Any, ...]]:
        """The logged commands called ``name`` (e.g. "move_cp", "servo_cp", "jaw.open")."""
        with self._lock:
            return [entry for entry in self.log if entry[0] == name]


class FakeDvrk:
    """The three modules the adapter imports, faked: ``.crtk``, ``.dvrk``, ``.PyKDL``.

    Args:
        convention: "tuple" (crtk 1.4: every getter returns ``(value, t)``) or "bare" (older ROS
            2 forks: the value, or ``[value, t]`` with ``extra=True``).
        initial_frame: the PSM setpoint at start (metres, PSM base frame).
        move_speed_m_s: speed of ``move_cp`` trajectories.
        servo_jump_limit_m: a ``servo_cp`` farther than this from the setpoint counts as a jump.
        time_fn, sleep_fn: the fake's clock (``time.monotonic`` / ``time.sleep`` by default).
        connected, can_enable, can_home: make the connection steps fail on purpose.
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
    ) -> None:
        if convention not in ("tuple", "bare"):
            raise ValueError("convention must be 'tuple' or 'bare'")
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
        self.rals: list[FakeRal] = []
        self.psms: list[FakePSM] = []
        self.crtk = SimpleNamespace(ral=self._make_ral, __name__="crtk (fake)")
        self.dvrk = SimpleNamespace(psm=self._make_psm, __name__="dvrk (fake)")
        self.PyKDL = SimpleNamespace(
            Frame=Frame, Vector=Vector, Rotation=Rotation, __name__="PyKDL (fake)"
        )

    def _make_ral(self, node_name: str) -> FakeRal:
        ral = FakeRal(node_name, self)
        self.rals.append(ral)
        return ral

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
