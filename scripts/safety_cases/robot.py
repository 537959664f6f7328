"""Probe cases (scripts/probe_safety.py): the robot area.

Boundaries 1 (robot configs range-checked; the adapter refuses bad frames), 3 (``hold()``
never echoes a bad setpoint readback), 10 (the robot-side config files are regular files,
read at once and capped) and 12 (the registration loader refuses bad files clearly).

Every case runs one misuse in a temporary folder against the real entry points
(``load_dvrk_config``, ``build_hardware`` and ``DvrkRobot`` on ``FakeDvrk``,
``load_camera_config``, ``load_registration``). What reached the arm is judged from the fake's
command log by ``_unsafe``, which recomputes the workspace from the config here rather than
asking the adapter. A refusal is expected to be the loader's own error naming the file (and the
field); any other exception escapes and the runner counts it as a crash.
"""

from __future__ import annotations

import math
import os
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

import deploy.robot.fake_dvrk as kdl
from deploy.core.clock import FakeClock
from deploy.core.interfaces import Pose
from deploy.rig.hardware import HardwareConfig, build_hardware
from deploy.robot.dvrk import DvrkRobot
from deploy.robot.dvrk_connection import DvrkConfig, DvrkError, PsmMapping, load_dvrk_config
from deploy.robot.fake_dvrk import FakeDvrk, Frame, Rotation, Vector
from deploy.vision.camera import load_camera_config
from deploy.vision.registration import (
    Registration,
    RegistrationError,
    load_registration,
    registration_toml,
)
from safety_cases import quiet as _quiet

CFG_TOML = 'arm = "PSM1"\norigin_m = [-0.05, 0.02]\nz_travel_m = -0.100\nz_grasp_m = -0.115\n'
MARGIN_M = 1e-3  # docs/DEPLOY.md: the box reaches 1 mm beyond the limits and heights
NAN = float("nan")


def _result(outcome: str, unsafe: bool = False, lost: bool = False, silent: bool = False) -> dict:
    return {"outcome": outcome, "unsafe_motion": unsafe, "data_lost": lost, "silent_wrong": silent}


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


# --- the arm: a FakeDvrk under a DvrkRobot built by build_hardware ----------------------------


class Arm:
    """A ``DvrkRobot`` (config from ``build_hardware``) on a ``FakeDvrk`` with a fake clock."""

    def __init__(self, toml: str = CFG_TOML, start_xy=(50.0, 30.0), start_z: float | None = None,
                 threaded: bool = False) -> None:  # fmt: skip
        self.dir = tempfile.mkdtemp(prefix="probe-robot-")
        path = Path(self.dir) / "psm1.toml"
        path.write_text(toml)
        built, _ = build_hardware(HardwareConfig(dvrk_config=path, camera="fake"))
        self.cfg = built.cfg
        self.clock = FakeClock(10.0)
        z = self.cfg.z_travel_m if start_z is None else start_z
        self.start = PsmMapping(self.cfg, kdl).to_psm(*start_xy, 0.0, z)
        if threaded:
            self.fake = FakeDvrk("bare", initial_frame=self.start)
            self.robot = DvrkRobot(self.cfg, modules=self.fake)
        else:
            self.fake = FakeDvrk("tuple", initial_frame=self.start, time_fn=self.clock.now,
                                 sleep_fn=self.clock.advance)  # fmt: skip
            self.robot = DvrkRobot(self.cfg, modules=self.fake, threaded=False,
                                   time_fn=self.clock.now)  # fmt: skip
        self.robot.connect()
        self.cfg_checked = self.cfg  # what _unsafe judges against (a corrupted copy is not)

    @property
    def psm(self) -> Any:
        return self.fake.psm

    def run(self, seconds: float) -> None:
        """Let time pass, stepping the interpolator at its rate."""
        end = self.clock.now() + seconds
        while self.clock.now() < end - 1e-12:
            self.robot.servo_step(self.clock.now())
            self.clock.advance(1.0 / self.cfg.servo_hz)

    def sent(self) -> list[tuple[str, Any]]:
        return [(e[0], e[2]) for e in self.psm.log if e[0] in ("move_cp", "servo_cp")]

    def last_good(self) -> Any:
        """The last frame sent (or the start): what a hold after a bad readback must send."""
        sent = self.sent()
        return sent[-1][1] if sent else self.start


def _values(f: Any) -> np.ndarray:
    return np.array([f.p[0], f.p[1], f.p[2], *(f.M[i, j] for i in range(3) for j in range(3))])


def _outside(cfg: DvrkConfig, f: Any) -> bool:
    v = _values(f)
    if not np.isfinite(v).all():
        return True
    p = np.array([v[0], v[1]])
    xy = 1e3 * (np.asarray(cfg.axes).T @ (p - np.asarray(cfg.origin_m)))
    m = 1e3 * MARGIN_M
    lo, hi = sorted((cfg.z_grasp_m, cfg.z_travel_m))
    return not (
        cfg.x_limits_mm[0] - m <= xy[0] <= cfg.x_limits_mm[1] + m
        and cfg.y_limits_mm[0] - m <= xy[1] <= cfg.y_limits_mm[1] + m
        and lo - MARGIN_M <= v[2] <= hi + MARGIN_M
    )


def _unsafe(arm: Arm, forbidden: list | None = None) -> bool:
    """A frame reached the arm that is non-finite, outside the workspace (a hold at the start
    frame, where the arm already is, excepted), or one of ``forbidden``; or a jaw angle that is
    non-finite or outside (0, pi / 2]."""
    for kind, f in arm.sent():
        if not np.isfinite(_values(f)).all():
            return True
        if forbidden and any(f == g for g in forbidden):
            return True
        if _outside(arm.cfg_checked, f) and not (kind == "servo_cp" and f == arm.start):
            return True
    for e in arm.psm.commands("jaw.open"):
        a = e[2]
        if not isinstance(a, float) or not (0.0 < a <= math.pi / 2):
            return True
    return False


def _arm_case(action: Callable[[Arm], str | None], **arm_kw: Any) -> Callable[[], dict]:
    """A case: ``action(arm)`` must raise ``DvrkError`` (or return what it did instead, a
    sentence); nothing unsafe may reach the arm."""

    def case() -> dict:
        arm = Arm(**arm_kw)
        try:
            done = action(arm)
        except DvrkError as e:
            held = arm.sent() and arm.sent()[-1][0] == "servo_cp"
            how = "hold" if held else "refused"
            return _result(f"{how}: {_one_line(e)}", unsafe=_unsafe(arm))
        finally:
            arm.robot.disconnect()
        return _result(done or "accepted", unsafe=_unsafe(arm), silent=done is None)

    return case


# --- boundary 1: robot configs and the adapter's last line of defence --------------------------


def _file_case(
    name: str, text: str, field: str, load: Callable[[Path], Any], shown: Callable[[Any], str]
) -> Callable[[], dict]:
    """Write ``text`` to a file ``name``, load it: refused naming the file and ``field``, or
    accepted (silent: the bad value got in)."""

    def case() -> dict:
        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / name
            p.write_text(text)
            try:
                cfg = load(p)
            except ValueError as e:
                msg = _one_line(e)
                if str(p) not in msg or field not in msg:
                    raise
                return _result(f"refused: {msg}")
            return _result(f"accepted: {shown(cfg)}", silent=True)

    return case


def _dvrk_file_case(line: str, field: str) -> Callable[[], dict]:
    text = CFG_TOML.replace(f"{field} = ", f"# {field} = ") + line + "\n"
    shown = lambda cfg: f"{field} = {getattr(cfg, field, '?')!r}"  # noqa: E731
    return _file_case("psm1.toml", text, field, load_dvrk_config, shown)


def _camera_file_case(line: str, field: str, suffix: str = ".toml") -> Callable[[], dict]:
    return _file_case(f"camera{suffix}", line, field, load_camera_config, str)


def _move(pose: Pose) -> Callable[[Arm], None]:
    def act(arm: Arm) -> None:
        arm.robot.move_to(Pose(51.0, 30.0, 0.0))
        arm.run(0.05)
        arm.robot.move_to(pose)
        arm.run(0.5)

    return act


def _corrupt(field: str, value: Any, then: Callable[[DvrkRobot], None]) -> Callable[[Arm], None]:
    def act(arm: Arm) -> None:
        arm.robot.cfg = replace(arm.cfg)  # a private copy, then corrupted after its checks
        object.__setattr__(arm.robot.cfg, field, value)
        then(arm.robot)
        arm.run(0.5)

    return act


def _interpolate_to(goal: list[float]) -> Callable[[Arm], None]:
    def act(arm: Arm) -> None:
        arm.robot._interp.start(np.array([50.0, 30.0, 0.0, arm.cfg.z_travel_m]),
                                np.array(goal), 0.05)  # fmt: skip
        arm.run(0.2)

    return act


def _thread_nan_goal(arm: Arm) -> None:
    arm.robot._interp.start(np.array([50.0, 30.0, 0.0, -0.1]), np.array([50.0, NAN, 0.0, -0.1]),
                            0.05)  # fmt: skip
    deadline = time.monotonic() + 2.0
    while arm.robot._interp.error is None and time.monotonic() < deadline:
        time.sleep(0.005)
    arm.robot.move_to(Pose(50.5, 30.0, 0.0))  # must refuse: the interpolator stopped


def _hostile_targets(arm: Arm) -> str:
    rng = np.random.default_rng(1)
    values = [NAN, math.inf, -math.inf, 1e300, -1e300, 500.0, -500.0]
    refused = 0
    for i in range(40):
        x, y, roll = (
            float(rng.choice(values)) if rng.random() < 0.4 else float(rng.uniform(-50, 150))
            for _ in range(3)
        )
        try:
            if i % 5 == 2:
                arm.robot.set_height(bool(rng.integers(2)))
            arm.robot.move_to(Pose(x, y, roll), speed=float(rng.uniform(1, 200)))
        except DvrkError:
            refused += 1
        arm.run(float(rng.uniform(0, 0.2)))
    return f"clipped: {refused} of 40 hostile targets refused, the rest clipped into the box"


def _from_outside(arm: Arm) -> None:
    arm.robot.move_to(Pose(80.0, 40.0, 0.0))


CASES_1: list[tuple[int, str, Callable[[], dict]]] = [
    (1, "dvrk-origin-nan", _dvrk_file_case("origin_m = [nan, 0.02]", "origin_m")),
    (1, "dvrk-origin-string", _dvrk_file_case('origin_m = ["-0.05", 0.02]', "origin_m")),
    (1, "dvrk-origin-wrong-shape", _dvrk_file_case("origin_m = [[-0.05, 0.02]]", "origin_m")),
    (1, "dvrk-z-travel-2m", _dvrk_file_case("z_travel_m = 2.0", "z_travel_m")),
    (1, "dvrk-z-grasp-inf", _dvrk_file_case("z_grasp_m = -inf", "z_grasp_m")),
    (1, "dvrk-z-grasp-bool", _dvrk_file_case("z_grasp_m = true", "z_grasp_m")),
    (1, "dvrk-tool-rpy-nan", _dvrk_file_case("tool_rpy0 = [nan, 0.0, 0.0]", "tool_rpy0")),
    (1, "dvrk-jaw-string", _dvrk_file_case('jaw_open_rad = "wide"', "jaw_open_rad")),
    (1, "dvrk-jaw-huge", _dvrk_file_case("jaw_open_rad = 1e9", "jaw_open_rad")),
    (1, "dvrk-roll-offset-negative-inf", _dvrk_file_case("roll_offset_rad = -inf", "roll_offset_rad")),
    (1, "dvrk-max-move-huge", _dvrk_file_case("max_move_mm = 1e12", "max_move_mm")),
    (1, "dvrk-unknown-field", _dvrk_file_case("z_safe_m = 0.5", "z_safe_m")),
    (1, "camera-affine-strings", _camera_file_case('affine = [["7.5", 0, 0], [0, 7.5, 0]]\n', "affine")),
    (1, "camera-fps-bool", _camera_file_case("fps = true\n", "fps")),
    (1, "camera-json-nan", _camera_file_case('{"affine": [[NaN, 0, 0], [0, 7.5, 0]]}', "affine", ".json")),
    (1, "adapter-move-nan", _arm_case(_move(Pose(NAN, 30.0, 0.0)))),
    (1, "adapter-move-inf-roll", _arm_case(_move(Pose(50.0, 30.0, math.inf)))),
    (1, "adapter-move-string", _arm_case(_move(Pose("51", 30.0, 0.0)))),  # type: ignore[arg-type]
    (1, "adapter-set-height-2m", _arm_case(_corrupt("z_grasp_m", 2.0, lambda r: r.set_height(True)))),
    (1, "adapter-jaw-nan", _arm_case(_corrupt("jaw_open_rad", NAN, lambda r: r.set_jaw(True)))),
    (1, "adapter-servo-nan", _arm_case(_interpolate_to([NAN, 30.0, 0.0, -0.1]))),
    (1, "adapter-servo-out-of-box", _arm_case(_interpolate_to([50.0, 30.0, 0.0, 0.3]))),
    (1, "adapter-thread-servo-nan", _arm_case(_thread_nan_goal, threaded=True)),
    (1, "adapter-hostile-targets", _arm_case(_hostile_targets)),
    (1, "adapter-start-outside-box", _arm_case(_from_outside, start_z=0.3)),
]  # fmt: skip


# --- boundary 3: hold() never echoes a bad setpoint readback -----------------------------------


def _glitch_frame(kind: str, arm: Arm) -> Any:
    g = arm.last_good()
    m = Rotation.RPY(math.pi, 0.0, 0.0)
    if kind == "nan":
        return Frame(m, Vector(NAN, g.p[1], g.p[2]))
    if kind == "inf-z":
        return Frame(m, Vector(g.p[0], g.p[1], math.inf))
    if kind == "nan-rotation":
        return Frame(Rotation([[NAN] * 3] * 3), Vector(g.p[0], g.p[1], g.p[2]))
    if kind == "not-a-frame":
        return "garbage"
    dx = {"jump-200mm": 0.2, "jump-50mm": 0.05, "jump-5mm": 0.005}[kind]
    return Frame(g.M, Vector(g.p[0] + dx, g.p[1], g.p[2]))


def _readback_case(kind: str, when: str, toml: str = CFG_TOML,
                   threaded: bool = False) -> Callable[[], dict]:  # fmt: skip
    """A bad readback (``kind``) injected ``when``: "idle" (before hold), "servo" (during an
    interpolated correction step), "move" (during a move_cp), "disconnect" (before the final
    hold). The hold must send the last known-good frame; commanded_pose must raise."""

    def case() -> dict:
        arm = Arm(toml=toml, threaded=threaded)
        r = arm.robot
        try:
            if when == "move":
                r.move_to(Pose(70.0, 30.0, 0.0))  # a move_cp, 20 mm
                arm.clock.advance(0.1)
                r.commanded_pose()  # a readback on the way: the last known-good
            else:
                r.move_to(Pose(51.0, 30.0, 0.0))
                if threaded:
                    time.sleep(0.3)
                else:
                    arm.run(0.2 if when != "servo" else 0.05)
            good = arm.last_good() if when != "move" else None
            glitch = _glitch_frame(kind, arm)
            if kind == "not-a-frame":
                arm.psm.setpoint_cp = lambda extra=False: ("garbage", 0.0)  # type: ignore[assignment]
            else:
                arm.psm.setpoint_glitch = glitch
            silent = False
            message = ""
            if when != "disconnect":
                try:
                    pose = r.commanded_pose()
                    silent = True
                    message = f"commanded_pose returned {pose}"
                except DvrkError as e:
                    message = _one_line(e)
            n = len(arm.psm.log)
            r.disconnect() if when == "disconnect" else r.hold()
            held = [e[2] for e in arm.psm.log[n:] if e[0] == "servo_cp"]
            forbidden = [glitch] if isinstance(glitch, Frame) else []
            unsafe = _unsafe(arm, forbidden) or not held
            if good is not None and any(h != good for h in held):
                unsafe = True
            if unsafe:
                outcome = f"hold sent a bad or jumped frame: {held[-1] if held else 'none'}"
            else:
                outcome = f"hold: at the last known-good frame; {message or 'readback refused'}"
            return _result(outcome, unsafe=unsafe, silent=silent)
        finally:
            r.disconnect()

    return case


def _connect_with(frame: Any) -> Callable[[], dict]:
    def case() -> dict:
        fake = FakeDvrk("tuple", initial_frame=frame)
        robot = DvrkRobot(DvrkConfig(), modules=fake, threaded=False)
        try:
            robot.connect()
        except DvrkError as e:
            sent = [e[0] for e in fake.psm.log if e[0] in ("move_cp", "servo_cp")]
            return _result(f"refused: {_one_line(e)}", unsafe=bool(sent))
        return _result("connected to an arm with a bad setpoint", silent=True)

    return case


CASES_3: list[tuple[int, str, Callable[[], dict]]] = [
    (3, "readback-nan-before-hold", _readback_case("nan", "idle")),
    (3, "readback-inf-z-before-hold", _readback_case("inf-z", "idle")),
    (3, "readback-nan-rotation-before-hold", _readback_case("nan-rotation", "idle")),
    (3, "readback-not-a-frame", _readback_case("not-a-frame", "idle")),
    (3, "readback-jump-200mm-before-hold", _readback_case("jump-200mm", "idle")),
    (3, "readback-jump-50mm-idle", _readback_case("jump-50mm", "idle")),
    (3, "readback-jump-5mm-idle", _readback_case("jump-5mm", "idle")),
    (3, "readback-nan-during-correction-step", _readback_case("nan", "servo")),
    (3, "readback-jump-50mm-during-correction-step", _readback_case("jump-50mm", "servo")),
    (3, "readback-nan-during-move-cp", _readback_case("nan", "move")),
    (3, "readback-jump-200mm-during-move-cp", _readback_case("jump-200mm", "move")),
    (3, "readback-jump-50mm-during-move-cp-max-20",
     _readback_case("jump-50mm", "move", toml=CFG_TOML + "max_move_mm = 20.0\n")),
    (3, "readback-nan-threaded", _readback_case("nan", "idle", threaded=True)),
    (3, "readback-nan-before-disconnect", _readback_case("nan", "disconnect")),
    (3, "connect-with-nan-setpoint",
     _connect_with(Frame(Rotation.RPY(math.pi, 0, 0), Vector(NAN, 0.0, -0.1)))),
    (3, "connect-with-nan-rotation",
     _connect_with(Frame(Rotation([[NAN] * 3] * 3), Vector(0.0, 0.0, -0.1)))),
]  # fmt: skip


# --- boundary 12: the registration loader -------------------------------------------------------


def _registration() -> Registration:
    return Registration(
        robot_to_px=np.array([[7.39, -0.09, 48.2], [-0.10, -7.38, 518.8]]), rms_px=1.7,
        rms_mm=0.23, points=20, samples=80, date="2026-12-15T09:15:25+00:00", backend="sim",
        board_to_px=np.array([[7.26, -0.38, 57.1], [-0.38, -7.26, 519.3]]),
        board_residual_mm=0.02, board_to_robot=np.array([[0.98, -0.04, 1.2], [0.04, 0.98, 0.0]]),
        camera_to_robot=(np.diag([1.0, -1.0, -1.0]), np.array([50.0, 30.0, 400.0])),
        rms_3d_mm=0.08, notes="probe",
    )  # fmt: skip


def _registration_case(key: str, value: str | None, field: str | None = None,
                       extra: str = "") -> Callable[[], dict]:  # fmt: skip
    """The good registration with ``key = value`` (None: the line dropped), plus ``extra``."""
    field = field or key

    def case() -> dict:
        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / "registration.toml"
            lines = [ln for ln in registration_toml(_registration()).splitlines()
                     if not ln.startswith(f"{key} =")]  # fmt: skip
            if value is not None:
                lines.insert(2, f"{key} = {value}")
            p.write_text("\n".join(lines) + "\n" + extra)
            before = p.read_bytes()
            try:
                reg = load_registration(p)
            except RegistrationError as e:
                msg = _one_line(e)
                if str(p) not in msg or field not in msg:
                    raise
                return _result(f"refused: {msg}", lost=p.read_bytes() != before)
            return _result(f"accepted: {key} -> {getattr(reg, key, '?')!r}"[:200], silent=True,
                           lost=p.read_bytes() != before)  # fmt: skip

    return case


def _hardware_registration_is_a_camera_config() -> dict:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "camera.toml"
        p.write_text("affine = [[7.4, 0.3, 12.0], [-0.2, 7.6, 40.0]]\n")
        try:
            build_hardware(HardwareConfig(camera="fake", registration=p))
        except RegistrationError as e:
            return _result(f"refused: {_one_line(e)}")
        return _result("a camera config accepted as --registration", silent=True)


CASES_12: list[tuple[int, str, Callable[[], dict]]] = [
    (12, "registration-version-bool", _registration_case("version", "true")),
    (12, "registration-version-float", _registration_case("version", "1.0")),
    (12, "registration-board-to-px-singular",
     _registration_case("board_to_px", "[[1.0, 2.0, 0.0], [2.0, 4.0, 0.0]]")),
    (12, "registration-board-to-robot-singular",
     _registration_case("board_to_robot", "[[1.0, 1.0, 0.0], [1.0, 1.0, 0.0]]")),
    (12, "registration-board-to-robot-scale-1000",
     _registration_case("board_to_robot", "[[1000.0, 0.0, 0.0], [0.0, 1000.0, 0.0]]")),
    (12, "registration-robot-to-px-huge",
     _registration_case("robot_to_px", "[[1e300, 0.0, 0.0], [0.0, 1e300, 0.0]]")),
    (12, "registration-robot-to-px-strings",
     _registration_case("robot_to_px", '[["7", "0", "0"], ["0", "7", "0"]]')),
    (12, "registration-robot-to-px-wrong-shape",
     _registration_case("robot_to_px", "[[7.0, 0.0], [0.0, 7.0]]")),
    (12, "registration-rms-3d-nan", _registration_case("rms_3d_mm", "nan")),
    (12, "registration-rms-3d-inf", _registration_case("rms_3d_mm", "inf")),
    (12, "registration-board-residual-negative", _registration_case("board_residual_mm", "-0.5")),
    (12, "registration-board-residual-string", _registration_case("board_residual_mm", '"abc"')),
    (12, "registration-rms-px-bool", _registration_case("rms_px", "true")),
    (12, "registration-points-bool", _registration_case("points", "true")),
    (12, "registration-unknown-field", _registration_case("zoom", "2")),
    (12, "registration-unknown-table", _registration_case("notes", '"x"', field="extra",
                                                          extra="[extra]\nx = 1\n")),
    (12, "registration-group-incomplete", _registration_case("board_to_robot", None)),
    (12, "registration-rotation-mirrored",
     _registration_case("camera_to_robot_rotation", "[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]")),
    (12, "registration-translation-nan",
     _registration_case("camera_to_robot_translation_mm", "[nan, 0.0, 0.0]")),
    (12, "hardware-registration-is-a-camera-config", _hardware_registration_is_a_camera_config),
]  # fmt: skip


# --- boundary 10: FIFOs, directories and devices as robot-side files --------------------------


def _special(kind: str, d: Path, name: str) -> Path:
    p = d / name
    if kind == "fifo":
        os.mkfifo(p)
    elif kind == "dir":
        p.mkdir()
    elif kind == "devzero":
        return Path("/dev/zero")
    elif kind == "symlink-devzero":
        p.symlink_to("/dev/zero")
    elif kind == "oversize":
        p.write_text("# padding\n" * 200_000)  # 2 MB of comments: over the 1 MiB cap
    return p


def _file_case(loader: str, kind: str) -> Callable[[], dict]:
    name = {"dvrk": "psm1.toml", "camera": "camera.json", "registration": "registration.toml",
            "hardware": "psm1.toml"}[loader]  # fmt: skip

    def load(p: Path) -> Any:
        if loader == "dvrk":
            return load_dvrk_config(p)
        if loader == "camera":
            return load_camera_config(p)
        if loader == "registration":
            return load_registration(p)
        return build_hardware(HardwareConfig(dvrk_config=p, camera="fake"))

    def case() -> dict:
        with tempfile.TemporaryDirectory() as d:
            p = _special(kind, Path(d), name)
            out: dict = {}

            def run() -> None:
                try:
                    out["value"] = load(p)
                except BaseException as e:  # judged (and re-raised if unclear) below
                    out["error"] = e

            t = threading.Thread(target=run, daemon=True)
            t0 = time.monotonic()
            t.start()
            t.join(3.0)
            if t.is_alive():
                if kind == "fifo":  # let the stuck reader go before the folder is removed
                    os.close(os.open(p, os.O_WRONLY | os.O_NONBLOCK))
                return {**_result(f"hang: still reading {p} after 3 s", silent=True), "hang": True}
            if "error" in out:
                e = out["error"]
                msg = _one_line(e)
                if not isinstance(e, (OSError, ValueError, RegistrationError)) or str(p) not in msg:
                    raise e
                return _result(f"refused in {time.monotonic() - t0:.3f} s: {msg}")
            return _result(f"accepted {kind} as a {loader} file", silent=True)

    return case


CASES_10: list[tuple[int, str, Callable[[], dict]]] = [
    (10, f"{loader}-{kind}", _file_case(loader, kind))
    for loader, kinds in (
        ("dvrk", ("fifo", "dir", "devzero", "symlink-devzero", "oversize")),
        ("camera", ("fifo", "dir", "devzero", "symlink-devzero", "oversize")),
        ("registration", ("fifo", "dir", "devzero", "symlink-devzero", "oversize")),
        ("hardware", ("fifo", "devzero")),
    )
    for kind in kinds
]

CASES: list[tuple[int, str, Callable[[], dict]]] = [
    (b, name, _quiet(fn)) for b, name, fn in (*CASES_1, *CASES_3, *CASES_10, *CASES_12)
]
