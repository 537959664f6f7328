"""A camera<->robot registration as it is kept: the ``Registration`` result and its TOML file.

``write_registration`` writes one file atomically (temporary file, then rename);
``load_registration`` reads it back, checking every field, with errors that name the file and the
field. The procedure that produces a registration (the tool visiting a grid under the camera) is
``deploy.rig.register``; the fits it uses are ``deploy.vision.registration_fit``. The file format
is in docs/DEPLOY.md, "Registration".
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from deploy.core.compat import tomllib
from deploy.core.files import read_regular_text, replace_into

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
    replace_into(tmp, p)
    return p


#: the largest magnitude of any entry of a map (px, px / mm, mm): far beyond a real one
MAP_LIMIT = 1e5
#: the largest camera-to-robot translation (mm)
TRANSLATION_LIMIT_MM = 1e6
#: residuals (px or mm) are in [0, RESIDUAL_LIMIT)
RESIDUAL_LIMIT = 1e3
#: board_to_robot maps mm to mm: its singular values lie in this range
BOARD_TO_ROBOT_SCALE = (0.5, 2.0)

_REQUIRED = ("version", "date", "backend", "points", "samples", "rms_px", "rms_mm", "robot_to_px")
#: fields that come together (the board frame; the 3-D pose)
_GROUPS = (
    ("board_to_px", "board_residual_mm", "board_to_robot"),
    ("camera_to_robot_rotation", "camera_to_robot_translation_mm", "rms_3d_mm"),
)
_KNOWN = {*_REQUIRED, *(k for g in _GROUPS for k in g), "notes"}


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _field(where: str, key: str) -> str:
    return f"{where}: [registration].{key}"


def _array(where: str, key: str, v: Any, shape: tuple[int, ...], limit: float) -> np.ndarray:
    """A finite float array of ``shape`` whose entries are numbers (not bools or strings) of
    magnitude at most ``limit``."""
    a = None
    if isinstance(v, list):
        try:
            a = np.array(v, dtype=object)
        except ValueError:  # ragged
            a = None
    if a is None or a.shape != shape or not all(_is_number(x) for x in a.ravel()):
        raise RegistrationError(
            f"{_field(where, key)} must be a {'x'.join(map(str, shape))} array of numbers"
        )
    a = a.astype(float)
    if not np.isfinite(a).all() or np.abs(a).max() > limit:
        raise RegistrationError(
            f"{_field(where, key)} must be finite with every entry within +-{limit:g}"
        )
    return a


def _affine(where: str, key: str, v: Any) -> np.ndarray:
    """A 2x3 affine whose 2x2 part has an inverse."""
    a = _array(where, key, v, (2, 3), MAP_LIMIT)
    if not abs(np.linalg.det(a[:, :2])) >= 1e-9:
        raise RegistrationError(f"{_field(where, key)} is singular (its 2x2 part has no inverse)")
    return a


def _residual(where: str, key: str, v: Any) -> float:
    if not _is_number(v) or not (math.isfinite(v) and 0 <= v < RESIDUAL_LIMIT):
        raise RegistrationError(
            f"{_field(where, key)} must be a number in [0, {RESIDUAL_LIMIT:g}), got {v!r}"
        )
    return float(v)


def _count(where: str, key: str, v: Any) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or not 3 <= v <= 10**7:
        raise RegistrationError(f"{_field(where, key)} must be an integer in [3, 1e7], got {v!r}")
    return v


def _text(where: str, key: str, v: Any) -> str:
    if not isinstance(v, str):
        raise RegistrationError(f"{_field(where, key)} must be a string, got {v!r}")
    return v


def load_registration(path: str | Path) -> Registration:
    """Read a registration TOML back; errors (``RegistrationError``) name the file and the
    field. The file must be a regular file (a FIFO, a directory or a device is refused at
    once), hold one ``[registration]`` table of the fields ``registration_toml`` writes, each
    of its type and range (docs/DEPLOY.md, "Registration"), and nothing else."""
    p = Path(path)
    try:
        doc = tomllib.loads(read_regular_text(p, what="registration file"))
    except OSError as e:  # the message names the path
        raise RegistrationError(str(e)) from None
    except ValueError as e:  # not UTF-8, or not TOML (TOMLDecodeError is a ValueError)
        text = str(e) if str(e).startswith(str(p)) else f"{p}: not valid TOML: {e}"
        raise RegistrationError(" ".join(text.split())) from None
    where = str(p)
    t = doc.get("registration")
    if not isinstance(t, dict):
        raise RegistrationError(f"{where}: expected a [registration] table (a registration file)")
    other = sorted(set(doc) - {"registration"})
    if other:
        raise RegistrationError(
            f"{where}: unknown table(s) or key(s) {other}; expected only [registration]"
        )
    unknown = sorted(set(t) - _KNOWN)
    if unknown:
        raise RegistrationError(
            f"{where}: unknown field(s) {unknown} in [registration]; allowed: {sorted(_KNOWN)}"
        )
    for key in _REQUIRED:
        if key not in t:
            raise RegistrationError(f"{_field(where, key)} is missing")
    for group in _GROUPS:
        present = [k for k in group if k in t]
        if present and len(present) < len(group):
            missing = next(k for k in group if k not in t)
            raise RegistrationError(
                f"{_field(where, missing)} is missing (it comes with {', '.join(present)})"
            )
    v = t["version"]
    if not isinstance(v, int) or isinstance(v, bool) or v != VERSION:
        raise RegistrationError(
            f"{_field(where, 'version')} must be the integer {VERSION}, got {v!r}"
        )
    r2p = _affine(where, "robot_to_px", t["robot_to_px"])
    b2p = b2r = board_residual = None
    if "board_to_px" in t:
        b2p = _affine(where, "board_to_px", t["board_to_px"])
        board_residual = _residual(where, "board_residual_mm", t["board_residual_mm"])
        b2r = _affine(where, "board_to_robot", t["board_to_robot"])
        sv = np.linalg.svd(b2r[:, :2], compute_uv=False)
        lo, hi = BOARD_TO_ROBOT_SCALE
        if not (lo <= sv.min() and sv.max() <= hi):
            raise RegistrationError(
                f"{_field(where, 'board_to_robot')} scales mm by {sv.min():.3g} to "
                f"{sv.max():.3g}; a board-to-robot map scales by {lo:g} to {hi:g}"
            )
    c2r = rms_3d = None
    if "camera_to_robot_rotation" in t:
        key = "camera_to_robot_rotation"
        r = _array(where, key, t[key], (3, 3), 1.0 + 1e-6)
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise RegistrationError(f"{_field(where, key)} is not a rotation")
        key = "camera_to_robot_translation_mm"
        tr = _array(where, key, t[key], (3,), TRANSLATION_LIMIT_MM)
        c2r = (r, tr)
        rms_3d = _residual(where, "rms_3d_mm", t["rms_3d_mm"])
    return Registration(
        robot_to_px=r2p,
        rms_px=_residual(where, "rms_px", t["rms_px"]),
        rms_mm=_residual(where, "rms_mm", t["rms_mm"]),
        points=_count(where, "points", t["points"]),
        samples=_count(where, "samples", t["samples"]),
        date=_text(where, "date", t["date"]),
        backend=_text(where, "backend", t["backend"]),
        board_to_px=b2p,
        board_residual_mm=board_residual,
        board_to_robot=b2r,
        camera_to_robot=c2r,
        rms_3d_mm=rms_3d,
        notes=_text(where, "notes", t.get("notes", "")),
    )
