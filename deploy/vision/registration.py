"""A camera<->robot registration as it is kept: the ``Registration`` result and its TOML file.

``write_registration`` writes one file atomically (temporary file, then rename);
``load_registration`` reads it back, checking every field, with errors that name the file and the
field. The procedure that produces a registration (the tool visiting a grid under the camera) is
``deploy.rig.register``; the fits it uses are ``deploy.vision.registration_fit``. The file format
is in docs/DEPLOY.md, "Registration".
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

VERSION = 1


class RegistrationError(RuntimeError):
    """Registration could not produce a map it trusts; the message says why."""


@dataclass(frozen=True)
class Registration:
    """What a registration found. Arrays are float; maps are 2x3 affines unless named."""

    robot_to_px: np.ndarray  # (2, 3) robot mm -> pixels
    rms_px: float  # residual RMS of the robot->pixel fit
    rms_mm: float  # the same in robot mm
    points: int  # grid points in the fit
    samples: int  # arrivals with the ball seen
    date: str  # ISO 8601, UTC
    backend: str
    board_to_px: np.ndarray | None = None  # (2, 3) from the peg layout
    board_residual_mm: float | None = None  # RMS of the layout fit
    board_to_robot: np.ndarray | None = None  # (2, 3)
    camera_to_robot: tuple[np.ndarray, np.ndarray] | None = None  # (R 3x3, t mm) when 3-D
    rms_3d_mm: float | None = None
    notes: str = ""
    detail: dict = field(default_factory=dict, compare=False)  # per-point data, not written


def _mat(a: np.ndarray) -> str:
    return "[" + ", ".join("[" + ", ".join(repr(float(v)) for v in row) + "]" for row in a) + "]"


def registration_toml(reg: Registration) -> str:
    lines = [
        "# Camera<->robot registration written by `ivs-deploy register` (docs/DEPLOY.md).",
        "[registration]",
        f"version = {VERSION}",
        f"date = {json.dumps(reg.date)}",
        f"backend = {json.dumps(reg.backend)}",
        f"points = {reg.points}",
        f"samples = {reg.samples}",
        f"rms_px = {reg.rms_px!r}",
        f"rms_mm = {reg.rms_mm!r}",
        f"robot_to_px = {_mat(reg.robot_to_px)}",
    ]
    if reg.board_to_px is not None:
        lines += [
            f"board_to_px = {_mat(reg.board_to_px)}",
            f"board_residual_mm = {reg.board_residual_mm!r}",
            f"board_to_robot = {_mat(reg.board_to_robot)}",
        ]
    if reg.camera_to_robot is not None:
        r, t = reg.camera_to_robot
        lines += [
            f"camera_to_robot_rotation = {_mat(r)}",
            f"camera_to_robot_translation_mm = [{', '.join(repr(float(v)) for v in t)}]",
            f"rms_3d_mm = {reg.rms_3d_mm!r}",
        ]
    lines.append(f"notes = {json.dumps(reg.notes)}")
    return "\n".join(lines) + "\n"


def write_registration(reg: Registration, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(registration_toml(reg))
    tmp.replace(p)
    return p


def _array(where: str, key: str, v: Any, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != shape or not np.isfinite(a).all():
        raise RegistrationError(f"{where}: [registration].{key} must be a finite {shape} array")
    return a


def load_registration(path: str | Path) -> Registration:
    """Read a registration TOML back; errors name the file and the field."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text())
    except OSError as e:
        raise RegistrationError(f"{p}: cannot read: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise RegistrationError(f"{p}: not valid TOML: {e}") from None
    t = doc.get("registration")
    if not isinstance(t, dict):
        raise RegistrationError(f"{p}: expected a [registration] table")
    for key in (
        "version",
        "date",
        "backend",
        "points",
        "samples",
        "rms_px",
        "rms_mm",
        "robot_to_px",
    ):
        if key not in t:
            raise RegistrationError(f"{p}: [registration].{key} is missing")
    if t["version"] != VERSION:
        raise RegistrationError(f"{p}: [registration].version {t['version']} is not {VERSION}")
    for key in ("points", "samples"):
        if not isinstance(t[key], int) or t[key] < 3:
            raise RegistrationError(f"{p}: [registration].{key} must be an integer >= 3")
    for key in ("rms_px", "rms_mm"):
        if not isinstance(t[key], (int, float)) or not 0 <= t[key] < 1e3:
            raise RegistrationError(f"{p}: [registration].{key} must be a number in [0, 1000)")
    r2p = _array(str(p), "robot_to_px", t["robot_to_px"], (2, 3))
    if abs(np.linalg.det(r2p[:, :2])) < 1e-9:
        raise RegistrationError(f"{p}: [registration].robot_to_px is singular")
    b2p = _array(str(p), "board_to_px", t["board_to_px"], (2, 3)) if "board_to_px" in t else None
    b2r = (
        _array(str(p), "board_to_robot", t["board_to_robot"], (2, 3))
        if "board_to_robot" in t
        else None
    )
    c2r = None
    if "camera_to_robot_rotation" in t:
        r = _array(str(p), "camera_to_robot_rotation", t["camera_to_robot_rotation"], (3, 3))
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise RegistrationError(
                f"{p}: [registration].camera_to_robot_rotation is not a rotation"
            )
        tr = _array(
            str(p), "camera_to_robot_translation_mm", t.get("camera_to_robot_translation_mm"), (3,)
        )
        c2r = (r, tr)
    return Registration(
        robot_to_px=r2p,
        rms_px=float(t["rms_px"]),
        rms_mm=float(t["rms_mm"]),
        points=int(t["points"]),
        samples=int(t["samples"]),
        date=str(t["date"]),
        backend=str(t["backend"]),
        board_to_px=b2p,
        board_residual_mm=float(t["board_residual_mm"]) if "board_residual_mm" in t else None,
        board_to_robot=b2r,
        camera_to_robot=c2r,
        rms_3d_mm=float(t["rms_3d_mm"]) if "rms_3d_mm" in t else None,
        notes=str(t.get("notes", "")),
    )
