"""The one connection to a dVRK arm through crtk, shared by the robot adapter and the recorder.

``deploy.robot.dvrk.DvrkRobot`` (commands the arm) and ``collect.dvrk_backend.DvrkBackend`` (only
reads it) both open the arm here: import crtk / dvrk / PyKDL (or take injected modules such as
``deploy.robot.fake_dvrk.FakeDvrk``), create the ral and the psm, spin, check the connections, and
shut down. ``crtk_value`` unwraps the two crtk return conventions in one place. ``DvrkConfig``
and ``PsmMapping`` fix the one frame convention (board mm <-> PSM base metres) that recorded
demonstrations and the deployed servo share; docs/DEPLOY.md explains how to register it.
"""

from __future__ import annotations

import importlib
import logging
import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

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
    """The arm did not connect, enable or home."""


@dataclass(frozen=True)
class DvrkConfig:
    """How to reach the PSM and how the board's robot frame maps onto it."""

    arm: str = "PSM1"  # dVRK arm name
    node_name: str = "ivs_deploy"  # ROS node name for crtk.ral
    timeout_s: float = 10.0  # for check_connections, enable and home
    home_on_connect: bool = True  # call psm.home() after enable
    # robot frame (mm) <-> PSM base frame (m)
    origin_m: tuple[float, float] = (0.0, 0.0)  # PSM (x, y) of the board origin
    axes: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 0.0), (0.0, 1.0))
    tool_rpy0: tuple[float, float, float] = (math.pi, 0.0, 0.0)  # tool orientation at roll 0
    roll_offset_rad: float = 0.0  # added to roll before mapping
    z_travel_m: float = -0.100  # PSM z while travelling (tool raised)
    z_grasp_m: float = -0.115  # PSM z to grasp / release (tool lowered)
    # safety limits at the actuator boundary (robot frame)
    x_limits_mm: tuple[float, float] = (-10.0, 111.4)  # board 101.4 mm plus margin
    y_limits_mm: tuple[float, float] = (-10.0, 73.0)  # board 63.0 mm plus margin
    roll_limits_rad: tuple[float, float] = (-math.pi, math.pi)
    max_move_mm: float = 150.0  # longest single move_to
    # how moves are sent
    small_move_mm: float = 3.0  # moves up to this are interpolated with servo_cp
    servo_hz: float = 200.0  # servo_cp rate of the interpolator
    default_speed_mm_s: float = 10.0  # interpolation speed when move_to gets none
    max_speed_mm_s: float = 30.0  # interpolation speed cap
    roll_speed_rad_s: float = 1.0  # interpolation speed of roll
    jaw_open_rad: float = math.radians(65.0)  # jaw opening to grasp (the FLS grasp: ~65 deg)

    def __post_init__(self) -> None:
        a = np.asarray(self.axes, dtype=float)
        if a.shape != (2, 2) or not np.allclose(a @ a.T, np.eye(2), atol=1e-6):
            raise ValueError(f"DvrkConfig.axes must be an orthonormal 2x2 matrix, got {self.axes}")
        for name in ("x_limits_mm", "y_limits_mm", "roll_limits_rad"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"DvrkConfig.{name} must be (low, high) with low < high")
        for name in (
            "timeout_s",
            "max_move_mm",
            "small_move_mm",
            "servo_hz",
            "default_speed_mm_s",
            "max_speed_mm_s",
            "roll_speed_rad_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"DvrkConfig.{name} must be positive, got {v!r}")


def _tupled(value: Any) -> Any:
    return tuple(_tupled(v) for v in value) if isinstance(value, list) else value


def dvrk_config_from_dict(d: dict[str, Any], where: str = "dvrk config") -> DvrkConfig:
    """A ``DvrkConfig`` from a dict (e.g. parsed TOML); errors name ``where`` and the field."""
    names = {f.name for f in fields(DvrkConfig)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown}; allowed: {sorted(names)}")
    try:
        return DvrkConfig(**{k: _tupled(v) for k, v in d.items()})
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: {e}") from e


def load_dvrk_config(path: str | Path) -> DvrkConfig:
    """Read a ``DvrkConfig`` from a TOML file (fields as in the dataclass)."""
    p = Path(path)
    try:
        d = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{p}: not valid TOML ({e})") from e
    return dvrk_config_from_dict(d, where=str(p))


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
        self.ral = mods.crtk.ral(cfg.node_name)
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

    def disconnect(self) -> None:
        shutdown = getattr(self.ral, "shutdown", None)
        if callable(shutdown):
            shutdown()
        self.psm = None

    def pose(self, result: Any) -> tuple[Pose, float]:
        """A crtk Cartesian getter's result as (pose in the robot frame, PSM z in m)."""
        assert self.mapping is not None, "connect() first"
        return self.mapping.from_psm(crtk_value(result))
