"""The one connection to a dVRK arm through crtk, shared by the robot adapter and the recorder.

``deploy.robot.dvrk.DvrkRobot`` (commands the arm) and ``collect.dvrk_backend.DvrkBackend`` (only
reads it) both open the arm here: import crtk / dvrk / PyKDL (or take injected modules such as
``deploy.robot.fake_dvrk.FakeDvrk``), create the ral and the psm, spin, check the connections and
wait for the arm's first messages. ``crtk_value`` / ``crtk_stamped`` unwrap the crtk return
conventions in one place, ``read_state`` turns a getter's "no (fresh) data" into one error.

What the real clients do, and what this connection does about it (docs/DEPLOY.md, "First
contact"):

- On ROS 1 crtk's ral calls ``rospy.init_node`` unless given a node, and a second
  ``init_node`` in one process raises: when the process already has a node (a camera opened
  first) the ral is made with ``node=`` so that it does not call it again.
- Getters raise before the first message arrives (``TimeoutError`` in crtk 1.4,
  ``RuntimeWarning`` in 1.2 / 1.3): ``connect`` waits for ``setpoint_cp`` and ``measured_cp``
  (``timeout_s``) before anyone reads them.
- ``ral.shutdown()`` raises on ROS 1 (crtk 1.4) and on ROS 2 shuts rclpy down for the whole
  process, the camera's node included: ``disconnect`` never calls it (the process's ROS
  context ends with the process). ``DvrkConfig``
and ``PsmMapping`` fix the one frame convention (board mm <-> PSM base metres) that recorded
demonstrations and the deployed servo share; docs/DEPLOY.md explains how to register it.
"""

from __future__ import annotations

import importlib
import logging
import math
import numbers
import re
import time
from dataclasses import dataclass, fields
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from deploy.core.compat import tomllib
from deploy.core.files import read_regular_text
from deploy.core.interfaces import Pose

log = logging.getLogger(__name__)

INSTALL_HINT = (
    "install the dVRK Python stack and source its workspace before starting ivs-deploy: "
    "crtk_python_client (module 'crtk'), dvrk_python (module 'dvrk') and PyKDL "
    "(apt: python3-pykdl / ros-<distro>-python-orocos-kdl), built with catkin (ROS 1) or colcon "
    "(ROS 2); see https://dvrk.readthedocs.io"
)


class DvrkUnavailableError(ImportError):
    """crtk, dvrk or PyKDL cannot be imported."""


class DvrkError(RuntimeError):
    """The arm did not connect, enable or home, or the adapter refused to command it."""


class DvrkConfigError(ValueError):
    """A ``DvrkConfig`` field (or a dVRK config file) that cannot be used; the message names
    the file and the field."""


TAU = 2.0 * math.pi
#: how far the workspace box reaches beyond the x/y limits and the two heights (m)
WORKSPACE_MARGIN_M = 1e-3
#: the jaw opening a command may ask for (rad): shut to ~90 degrees
JAW_OPEN_RANGE_RAD = (0.05, math.pi / 2)
#: the vertical stroke |z_travel_m - z_grasp_m| (m)
Z_STROKE_RANGE_M = (0.001, 0.1)

#: field -> (kind, low, high, unit) for every ``DvrkConfig`` field. Kinds: "name" (letters,
#: digits, "_"), "bool", "num", "pair" / "triple" (numbers), "axes" (2x2). docs/DEPLOY.md has
#: the same table.
_SPEC: dict[str, tuple[str, float, float, str]] = {
    "arm": ("name", 0, 0, ""),
    "node_name": ("name", 0, 0, ""),
    "timeout_s": ("num", 0.1, 600.0, "s"),
    "home_on_connect": ("bool", 0, 0, ""),
    "origin_m": ("pair", -1.0, 1.0, "m"),
    "axes": ("axes", -2.0, 2.0, ""),
    "tool_rpy0": ("triple", -TAU, TAU, "rad"),
    "roll_offset_rad": ("num", -TAU, TAU, "rad"),
    "z_travel_m": ("num", -1.0, 1.0, "m"),
    "z_grasp_m": ("num", -1.0, 1.0, "m"),
    "x_limits_mm": ("pair", -300.0, 300.0, "mm"),
    "y_limits_mm": ("pair", -300.0, 300.0, "mm"),
    "roll_limits_rad": ("pair", -TAU, TAU, "rad"),
    "max_move_mm": ("num", 0.1, 300.0, "mm"),
    "small_move_mm": ("num", 0.01, 20.0, "mm"),
    "servo_hz": ("num", 10.0, 1000.0, "Hz"),
    "default_speed_mm_s": ("num", 0.1, 100.0, "mm/s"),
    "max_speed_mm_s": ("num", 0.1, 100.0, "mm/s"),
    "roll_speed_rad_s": ("num", 0.01, 10.0, "rad/s"),
    "jaw_open_rad": ("num", *JAW_OPEN_RANGE_RAD, "rad"),
}
_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,63}")


@dataclass(frozen=True)
class DvrkConfig:
    """How to reach the PSM and how the board's robot frame maps onto it.

    Every field is checked when the config is built (``DvrkConfigError`` naming it): of its
    type (a bool is not a number, a string is not a number), finite and inside the range given
    here; lists become tuples of floats. The PSM base frame is the arm's RCM (or the SUJ / ECM
    base on a full system): a point of the tool's reach lies well within 1 m of it."""

    arm: str = "PSM1"  # dVRK arm name: letters, digits, "_" (at most 64)
    node_name: str = "ivs_deploy"  # ROS node name for crtk.ral: as arm
    timeout_s: float = 10.0  # for check_connections, enable and home: [0.1, 600] s
    home_on_connect: bool = True  # call psm.home() after enable: true or false
    # robot frame (mm) <-> PSM base frame (m)
    origin_m: tuple[float, float] = (0.0, 0.0)  # PSM (x, y) of the board origin: [-1, 1] m each
    # board x, y axes in the PSM base frame: orthonormal 2x2 (det +-1)
    axes: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 0.0), (0.0, 1.0))
    # tool orientation (RPY) at roll 0: [-2 pi, 2 pi] rad each
    tool_rpy0: tuple[float, float, float] = (math.pi, 0.0, 0.0)
    roll_offset_rad: float = 0.0  # added to roll before mapping: [-2 pi, 2 pi] rad
    # PSM z while travelling (tool raised) and to grasp / release (tool lowered): [-1, 1] m
    # each, 1 to 100 mm apart
    z_travel_m: float = -0.100
    z_grasp_m: float = -0.115
    # safety limits at the actuator boundary (robot frame): low < high, each in [-300, 300] mm
    x_limits_mm: tuple[float, float] = (-10.0, 111.4)  # board 101.4 mm plus margin
    y_limits_mm: tuple[float, float] = (-10.0, 73.0)  # board 63.0 mm plus margin
    roll_limits_rad: tuple[float, float] = (-math.pi, math.pi)  # each in [-2 pi, 2 pi]
    # longest single move_to, and the largest jump of the setpoint readback from its expected
    # path that is not a fault: [0.1, 300] mm
    max_move_mm: float = 150.0
    # how moves are sent
    small_move_mm: float = 3.0  # moves up to this are interpolated with servo_cp: (0, 20] mm
    servo_hz: float = 200.0  # servo_cp rate of the interpolator: [10, 1000] Hz
    default_speed_mm_s: float = 10.0  # interpolation speed when move_to gets none: [0.1, 100]
    max_speed_mm_s: float = 30.0  # interpolation speed cap: [0.1, 100] mm/s
    roll_speed_rad_s: float = 1.0  # interpolation speed of roll: [0.01, 10] rad/s
    # jaw opening to grasp (the FLS grasp: ~65 deg): [0.05, pi / 2] rad
    jaw_open_rad: float = math.radians(65.0)

    def __post_init__(self) -> None:
        for name, spec in _SPEC.items():
            object.__setattr__(self, name, _checked(name, spec, getattr(self, name)))
        a = np.asarray(self.axes, dtype=float)
        if not np.allclose(a @ a.T, np.eye(2), atol=1e-6):
            raise DvrkConfigError(
                f"DvrkConfig.axes must be an orthonormal 2x2 matrix, got {_show(self.axes)}"
            )
        for name in ("x_limits_mm", "y_limits_mm", "roll_limits_rad"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise DvrkConfigError(f"DvrkConfig.{name} must be (low, high) with low < high")
        stroke = abs(self.z_travel_m - self.z_grasp_m)
        lo, hi = Z_STROKE_RANGE_M
        if not lo <= stroke <= hi:
            raise DvrkConfigError(
                f"DvrkConfig.z_grasp_m = {self.z_grasp_m} m is {1e3 * stroke:.1f} mm from "
                f"z_travel_m = {self.z_travel_m} m; the two heights must be "
                f"{1e3 * lo:g} to {1e3 * hi:g} mm apart"
            )


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_number(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


def _checked(name: str, spec: tuple[str, float, float, str], value: Any) -> Any:
    """``value`` of field ``name`` checked against ``spec`` (see ``_SPEC``), normalised."""
    kind, lo, hi, unit = spec
    where = f"DvrkConfig.{name}"
    if kind == "name":
        if not isinstance(value, str) or not _NAME.fullmatch(value):
            raise DvrkConfigError(
                f"{where} must be a name of letters, digits and '_' (at most 64, starting with "
                f"a letter), got {_show(value)}"
            )
        return value
    if kind == "bool":
        if not isinstance(value, (bool, np.bool_)):
            raise DvrkConfigError(f"{where} must be true or false, got {_show(value)}")
        return bool(value)
    if kind == "num":
        return _number(where, value, lo, hi, unit)
    if kind == "axes":
        rows = _sequence(where, value, 2, "a 2x2 matrix of numbers")
        return tuple(
            tuple(_number(f"{where}[{i}][{j}]", v, lo, hi, unit) for j, v in enumerate(row))
            for i, row in enumerate(_sequence(where, r, 2, "a 2x2 matrix of numbers") for r in rows)
        )
    n = 2 if kind == "pair" else 3
    items = _sequence(where, value, n, f"a list of {n} numbers")
    return tuple(_number(f"{where}[{i}]", v, lo, hi, unit) for i, v in enumerate(items))


def _sequence(where: str, value: Any, n: int, what: str) -> list:
    if not isinstance(value, (list, tuple, np.ndarray)) or len(value) != n:
        raise DvrkConfigError(f"{where} must be {what}, got {_show(value)}")
    return list(value)


def _number(where: str, value: Any, lo: float, hi: float, unit: str) -> float:
    if not _is_number(value):
        raise DvrkConfigError(f"{where} must be a number, got {_show(value)}")
    v = float(value)
    if not (math.isfinite(v) and lo <= v <= hi):
        u = f" {unit}" if unit else ""
        raise DvrkConfigError(f"{where} = {v}{u} is out of range [{lo:g}, {hi:g}]{u}")
    return v


def dvrk_config_from_dict(d: dict[str, Any], where: str = "dvrk config") -> DvrkConfig:
    """A ``DvrkConfig`` from a dict (e.g. parsed TOML); errors name ``where`` and the field."""
    if not isinstance(d, dict):
        raise DvrkConfigError(f"{where}: expected a table of DvrkConfig fields")
    names = {f.name for f in fields(DvrkConfig)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise DvrkConfigError(f"{where}: unknown field(s) {unknown}; allowed: {sorted(names)}")
    try:
        return DvrkConfig(**d)
    except (TypeError, ValueError) as e:
        raise DvrkConfigError(f"{where}: {e}") from None


def load_dvrk_config(path: str | Path) -> DvrkConfig:
    """Read a ``DvrkConfig`` from a TOML file (fields as in the dataclass). A path that is not
    a regular file (a FIFO, a directory, a device) is refused at once (``OSError`` naming it);
    a bad field raises ``DvrkConfigError`` naming the file and the field."""
    p = Path(path)
    text = read_regular_text(p, what="dVRK config")
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise DvrkConfigError(f"{p}: not valid TOML ({e})") from None
    return dvrk_config_from_dict(d, where=str(p))


def dvrk_config_toml(cfg: DvrkConfig) -> str:
    """``cfg`` as the TOML file `load_dvrk_config` reads back to the same config."""

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (tuple, list)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(float(v)) if isinstance(v, float) else str(v)

    return "".join(f"{f.name} = {value(getattr(cfg, f.name))}\n" for f in fields(cfg))


def ros_version(mods: Any) -> int:
    """The ROS version crtk was built for (``crtk.ral.ros_version()``; 2 when it cannot say,
    as crtk does without ``ROS_VERSION``)."""
    probe = getattr(getattr(mods.crtk, "ral", None), "ros_version", None)
    try:
        v = int(probe()) if callable(probe) else 2
    except Exception:  # an old crtk without the static method
        v = 2
    return 1 if v == 1 else 2


def import_dvrk_modules() -> SimpleNamespace:
    """Import crtk, dvrk and PyKDL, or raise ``DvrkUnavailableError`` saying what to install."""
    mods: dict[str, Any] = {}
    missing: list[str] = []
    for name in ("crtk", "dvrk", "PyKDL"):
        try:
            mods[name] = importlib.import_module(name)
        except ImportError:
            missing.append(name)
    if missing:
        raise DvrkUnavailableError(
            f"the dVRK backend cannot import {', '.join(missing)}: {INSTALL_HINT}"
        )
    return SimpleNamespace(**mods)


def crtk_value(result: Any) -> Any:
    """The value of a crtk getter: crtk 1.4 returns (value, t) (or (p, v, e, t) for joint
    states); older forks return the bare value (or [p, v, e])."""
    if isinstance(result, (tuple, list)):
        return result[0]
    return result


def crtk_stamped(result: Any) -> tuple[Any, float | None]:
    """A crtk getter's (value, stamp in s): crtk 1.4's ``(value, t)`` / ``(p, v, e, t)``; a
    bare value (crtk 1.2 / 1.3 without ``extra``) has no stamp (None)."""
    if isinstance(result, (tuple, list)):
        last = result[-1] if len(result) in (2, 4) else None
        return result[0], (float(last) if _is_number(last) else None)
    return result, None


class DvrkStateError(DvrkError):
    """A getter had no (fresh, valid) data: nothing received yet, nothing for longer than
    crtk's connection timeout, or a stamp of 0 (dVRK 2.4's mark of invalid data)."""


def read_state(psm_part: Any, name: str, arm: str) -> tuple[Any, float | None]:
    """``psm_part.<name>()`` as (value, stamp); ``DvrkStateError`` naming the arm and the
    topic when the getter has no data (crtk 1.4 ``TimeoutError``, 1.2 / 1.3
    ``RuntimeWarning``) or stamps it 0."""
    try:
        value, stamp = crtk_stamped(getattr(psm_part, name)())
    except (TimeoutError, RuntimeWarning) as e:
        raise DvrkStateError(
            f"{arm}: no fresh {name} from the console ({e}): is the console running and "
            "publishing this arm?"
        ) from None
    if stamp == 0.0:
        raise DvrkStateError(
            f"{arm}: {name} is stamped 0, the console's mark of invalid data (is the arm "
            "powered and homed?)"
        )
    return value, stamp


def _wrap_angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class PsmMapping:
    """Robot frame (x mm, y mm, roll rad) + height (m) <-> PSM Cartesian frame (PyKDL)."""

    def __init__(self, cfg: DvrkConfig, kdl: Any) -> None:
        self.kdl = kdl
        self.origin = np.asarray(cfg.origin_m, dtype=float)
        self.axes = np.asarray(cfg.axes, dtype=float)
        self.sign = 1.0 if np.linalg.det(self.axes) > 0 else -1.0
        self.roll_offset = cfg.roll_offset_rad
        self.m0 = kdl.Rotation.RPY(*cfg.tool_rpy0)
        self.m0_inv = self.m0.Inverse()

    def to_psm(self, x_mm: float, y_mm: float, roll: float, z_m: float) -> Any:
        p = self.origin + 1e-3 * (self.axes @ np.array([x_mm, y_mm]))
        rot = self.kdl.Rotation.RotZ(self.sign * (roll + self.roll_offset)) * self.m0
        return self.kdl.Frame(rot, self.kdl.Vector(float(p[0]), float(p[1]), float(z_m)))

    def from_psm(self, frame: Any) -> tuple[Pose, float]:
        """(pose in the robot frame, PSM z in m)."""
        p = np.array([frame.p[0], frame.p[1]], dtype=float)
        xy = 1e3 * (self.axes.T @ (p - self.origin))
        r = frame.M * self.m0_inv
        theta = math.atan2(r[1, 0], r[0, 0])
        roll = _wrap_angle(self.sign * theta - self.roll_offset)
        return Pose(float(xy[0]), float(xy[1]), roll), float(frame.p[2])


def frame_arrays(frame: Any) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,) m, rotation (3, 3)) of a PyKDL frame as float arrays; raises
    ``TypeError`` / ``ValueError`` / ``AttributeError`` / ``IndexError`` for anything else."""
    p = np.array([float(frame.p[i]) for i in range(3)])
    r = np.array([[float(frame.M[i, j]) for j in range(3)] for i in range(3)])
    return p, r


def frame_problem(frame: Any) -> str | None:
    """Why ``frame`` is no usable Cartesian frame (not a frame, non-finite, its rotation not a
    rotation), or None."""
    try:
        p, r = frame_arrays(frame)
    except Exception as e:  # noqa: BLE001 - whatever it is, it is not a frame
        return f"not a Cartesian frame ({type(e).__name__})"
    if not np.isfinite(p).all():
        return f"non-finite position (p = {_xyz(p)} m)"
    if not np.isfinite(r).all():
        return "non-finite rotation"
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0:
        return "its rotation is not a rotation"
    return None


def _xyz(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:.4f}" for v in p) + ")"


class PsmWorkspace:
    """The box every frame the adapter sends must lie in, in the PSM base frame (m).

    x, y: the ``x_limits_mm`` x ``y_limits_mm`` rectangle of the robot frame mapped through the
    frame map (``origin_m + 1e-3 * axes @ [x, y]``: a rectangle turned by ``axes``); z: between
    ``z_grasp_m`` and ``z_travel_m``. Each is widened by ``margin_m`` (``WORKSPACE_MARGIN_M``).
    ``lo_m`` / ``hi_m`` bound the box axis by axis (PSM x, y, z)."""

    def __init__(self, cfg: DvrkConfig, margin_m: float = WORKSPACE_MARGIN_M) -> None:
        self.origin = np.asarray(cfg.origin_m, dtype=float)
        self.axes = np.asarray(cfg.axes, dtype=float)
        m = 1e3 * margin_m
        self.x_mm = (cfg.x_limits_mm[0] - m, cfg.x_limits_mm[1] + m)
        self.y_mm = (cfg.y_limits_mm[0] - m, cfg.y_limits_mm[1] + m)
        zs = sorted((cfg.z_grasp_m, cfg.z_travel_m))
        self.z_m = (zs[0] - margin_m, zs[1] + margin_m)
        corners = np.array(
            [self.origin + 1e-3 * (self.axes @ [x, y]) for x in self.x_mm for y in self.y_mm]
        )
        self.lo_m = np.array([*corners.min(axis=0), self.z_m[0]])
        self.hi_m = np.array([*corners.max(axis=0), self.z_m[1]])

    def problem(self, frame: Any) -> str | None:
        """Why ``frame`` may not be sent (not a frame, non-finite, outside the box), or None."""
        why = frame_problem(frame)
        if why is not None:
            return why
        p, _ = frame_arrays(frame)
        xy = 1e3 * (self.axes.T @ (p[:2] - self.origin))
        for name, v, (lo, hi) in (("board x", xy[0], self.x_mm), ("board y", xy[1], self.y_mm)):
            if not lo <= v <= hi:
                return f"{name} = {v:.1f} mm is outside the workspace [{lo:g}, {hi:g}] mm"
        lo, hi = self.z_m
        if not lo <= p[2] <= hi:
            return f"z = {p[2]:.4f} m is outside the workspace [{lo:.4f}, {hi:.4f}] m"
        return None


class DvrkConnection:
    """An open ral + psm for one arm; ``connect`` neither enables, homes nor moves the arm.

    Args:
        cfg: arm name, node name and connection timeout (``DvrkConfig``).
        modules: an object with ``crtk``, ``dvrk`` and ``PyKDL`` attributes (a fake); None
            imports the real ones at ``connect()``.
    """

    def __init__(self, cfg: DvrkConfig, modules: Any = None) -> None:
        self.cfg = cfg
        self._modules = modules
        self.modules: Any = None
        self.ral: Any = None
        self.psm: Any = None
        self.mapping: PsmMapping | None = None

    def connect(self) -> None:
        cfg = self.cfg
        mods = self._modules if self._modules is not None else import_dvrk_modules()
        self.modules = mods
        self.mapping = PsmMapping(cfg, mods.PyKDL)
        self.ros_version = ros_version(mods)
        self.ral = self._make_ral(mods)
        self.psm = mods.dvrk.psm(self.ral, cfg.arm)
        spin = getattr(self.ral, "spin", None)
        if callable(spin):
            spin()
        try:
            self.ral.check_connections(cfg.timeout_s)
        except Exception as e:
            raise DvrkError(
                f"{cfg.arm}: no connection to the dVRK console within {cfg.timeout_s} s "
                f"(is the console running, and ROS sourced?): {e}"
            ) from e
        self.wait_for_data(("setpoint_cp", "measured_cp"), stamped=False)

    def _make_ral(self, mods: Any) -> Any:
        """crtk's ral; on ROS 1, when this process already has a node (a camera subscribed
        first), one that does not call ``rospy.init_node`` again."""
        name = self.cfg.node_name
        if self.ros_version == 1:
            rospy = getattr(mods, "rospy", None) or importlib.import_module("rospy")
            if rospy.core.is_initialized():
                log.info("ROS 1 node already initialised in this process: crtk joins it")
                return mods.crtk.ral(name, node=rospy)
        return mods.crtk.ral(name)

    def wait_for_data(self, names: tuple[str, ...], stamped: bool = True) -> None:
        """Wait (``cfg.timeout_s``, polling every 10 ms on the modules' ``sleep``) until each
        getter in ``names`` returns data (and, ``stamped``, a non-zero stamp);
        ``DvrkStateError`` naming the first that did not."""
        cfg = self.cfg
        sleep = getattr(self.modules, "sleep", None) or time.sleep
        polls = max(1, int(math.ceil(cfg.timeout_s / 0.01)))
        for name in names:
            for i in range(polls):
                try:
                    if stamped:
                        read_state(self.psm, name, cfg.arm)
                    else:
                        getattr(self.psm, name)()
                    break
                except (TimeoutError, RuntimeWarning, DvrkStateError) as e:
                    if i == polls - 1:
                        raise DvrkStateError(
                            f"{cfg.arm}: no {name} from the console within {cfg.timeout_s} s "
                            f"({e}): is the arm named right, and the console publishing it?"
                        ) from None
                    sleep(0.01)

    def disconnect(self) -> None:
        """Drop the psm and the ral. ``ral.shutdown()`` is never called (module docstring):
        on ROS 2 it would stop every node of the process, on ROS 1 it raises."""
        self.psm = None
        self.ral = None

    def pose(self, result: Any) -> tuple[Pose, float]:
        """A crtk Cartesian getter's result as (pose in the robot frame, PSM z in m)."""
        assert self.mapping is not None, "connect() first"
        return self.mapping.from_psm(crtk_value(result))
