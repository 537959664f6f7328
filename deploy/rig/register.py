"""Camera<->robot registration: the tool visits a grid while a ball on its shaft is seen.

``register(cfg) -> Registration`` (``ivs-deploy register``). The tool moves, slowly and at
travel height, through a grid of points inside ``x_mm`` x ``y_mm``; each point is reached
``approaches`` times, each time along a different direction from a pre-point ``approach_mm``
away, so the dead band and friction lag of the cables (which leave the tip behind along the
last motion) average out. After each arrival the tool settles, one frame is read and the ball
found in it (a blue ball by colour, sub-pixel centroid). The fit pairs the ball's pixel with
the robot's *encoder* pose plus the ball's offset from the tip (``marker_offset_mm``): that is
what the robot knows, and what registration on the real arm does; the cable error between the
encoder pose and the true tip is in the residual and in the map, never corrected from truth.

Fits (``deploy.vision.registration_fit``): ``robot_to_px`` a 2x3 affine by least squares (the
orthographic top-down camera); when frames carry depth and pinhole intrinsics, also a 3-D rigid
``camera_to_robot`` (Umeyama, reflection-checked). The board frame comes from the detected peg
layout of one height frame (``deploy.vision.perception.locate_board``): ``board_to_px``, and
``board_to_robot = robot_to_px^-1 o board_to_px``.

Refusals (``RegistrationError``, naming why): fewer than ``min_points`` points with the ball
seen, points on a line, a residual RMS above ``max_rms_mm``, the ball not found at more than
``max_missed`` arrivals. Safety: targets must lie inside the config's grid box, which must lie
inside ``limits_mm``; every move is at most ``max_step_mm`` long and at most ``speed_mm_s``; a
move that is clipped by the robot, or that does not finish within ``move_timeout_s``, or a run
longer than ``max_time_s``, stops the run; the robot is told to hold in ``finally``.

The result is one TOML file (``write_registration``; ``load_registration`` reads it back,
checking every field). See docs/DEPLOY.md, "Registration".
"""

from __future__ import annotations

import datetime as _dt
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from deploy.core.interfaces import Pose
from deploy.rig.hardware import HardwareConfig
from deploy.vision.perception import PerceptionConfig, PerceptionError, locate_board
from deploy.vision.registration import (
    Registration,
    RegistrationError,
    write_registration,
)
from deploy.vision.registration_fit import (
    DegenerateFit,
    backproject,
    compose_affine,
    fit_affine_2d,
    fit_rigid_3d,
    invert_affine,
)
from deploy.vision.rgbd import RgbdHeightCamera

log = logging.getLogger(__name__)

# The sim's ball: 14 mm from the tip along the shaft's top-view direction (sim2d.render.Fiducial;
# deploy does not import sim2d at module level, a test keeps the two equal).
SIM_MARKER_OFFSET_MM = (14.0 * 0.45 / math.hypot(0.45, 1.0), 14.0 / math.hypot(0.45, 1.0))


@dataclass(frozen=True)
class BallDetector:
    """A coloured ball by HSV threshold (OpenCV hue 0-180). Defaults: a blue ball."""

    hue: tuple[int, int] = (100, 130)  # hue range
    min_saturation: int = 110
    min_value: int = 60
    min_area_px: int = 30  # smaller blobs are noise
    max_area_px: int = 20000

    def find(self, rgb: np.ndarray) -> tuple[float, float] | None:
        """Sub-pixel centre (u, v) of the largest blob of the colour, or None."""
        hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
        lo = np.array([self.hue[0], self.min_saturation, self.min_value], np.uint8)
        hi = np.array([self.hue[1], 255, 255], np.uint8)
        mask = cv2.inRange(hsv, lo, hi)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n < 2:
            return None
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        area = int(stats[k, cv2.CC_STAT_AREA])
        if not self.min_area_px <= area <= self.max_area_px:
            return None
        x, y, w, h = (int(stats[k, i]) for i in range(4))
        # fill the blob's holes (specular highlight, noise), then take the area centroid
        blob = (labels[y : y + h, x : x + w] == k).astype(np.uint8)
        cnts, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        filled = np.zeros_like(blob)
        cv2.drawContours(filled, cnts, -1, 1, -1)
        m = cv2.moments(filled, binaryImage=True)
        if m["m00"] <= 0:
            return None
        return (x + m["m10"] / m["m00"], y + m["m01"] / m["m00"])


@dataclass(frozen=True)
class RegistrationConfig:
    """One registration run. Millimetres, seconds, pixels; robot frame."""

    backend: str = "sim"  # "sim" or "dvrk"
    out: Path | None = None  # TOML to write; None: do not write
    # the grid (robot frame) and how it is visited
    x_mm: tuple[float, float] = (10.0, 85.0)  # grid x range
    y_mm: tuple[float, float] = (4.0, 46.0)  # grid y range (the ball must stay in view)
    nx: int = 5  # grid columns
    ny: int = 4  # grid rows
    approaches: int = 4  # arrivals per point, along +x, +y, -x, -y (2: +x, -x)
    approach_mm: float = 4.0  # length of the final leg into each point
    roll: float = 0.0  # jaw roll held during the run (rad)
    speed_mm_s: float = 10.0  # speed of every move
    settle_s: float = 0.4  # wait after a move before the frame is read
    marker_offset_mm: tuple[float, float] = SIM_MARKER_OFFSET_MM  # ball centre minus tip (top)
    detector: BallDetector = field(default_factory=BallDetector)
    # safety
    limits_mm: tuple[float, float, float, float] = (-8.0, 109.4, -8.0, 80.0)  # x0 x1 y0 y1
    max_step_mm: float = 30.0  # longest single move_to; longer moves are split
    move_timeout_s: float = 20.0  # one move must finish within this
    max_time_s: float = 900.0  # the whole run
    # acceptance
    min_points: int = 12  # grid points with the ball seen
    max_missed: int = 2  # arrivals without the ball that are tolerated
    max_rms_mm: float = 0.8  # refuse a fit whose residual RMS (in robot mm) is larger
    # sim backend
    instrument: str = "A"  # sim instrument profile
    camera: str | None = None  # sim camera profile (None = default)
    seed: int = 0  # sim episode seed
    # dvrk backend
    hardware: HardwareConfig | None = None  # arm, frame map and camera; None = the defaults

    def __post_init__(self) -> None:
        if self.backend not in ("sim", "dvrk"):
            raise ValueError(
                f"RegistrationConfig.backend must be 'sim' or 'dvrk', got {self.backend!r}"
            )
        if self.nx < 2 or self.ny < 2 or self.nx * self.ny < self.min_points:
            raise ValueError(
                f"RegistrationConfig.nx x ny = {self.nx} x {self.ny} gives fewer than "
                f"min_points = {self.min_points} points (and both must be >= 2)"
            )
        if self.min_points < 4:
            raise ValueError("RegistrationConfig.min_points must be >= 4")
        if self.approaches not in (2, 4):
            raise ValueError("RegistrationConfig.approaches must be 2 or 4")
        x0, x1, y0, y1 = self.limits_mm
        for name, (lo, hi), (llo, lhi) in (
            ("x_mm", self.x_mm, (x0, x1)),
            ("y_mm", self.y_mm, (y0, y1)),
        ):
            if not lo < hi:
                raise ValueError(f"RegistrationConfig.{name} must be (low, high) with low < high")
            m = self.approach_mm
            if lo - m < llo or hi + m > lhi:
                raise ValueError(
                    f"RegistrationConfig.{name} = {(lo, hi)} with approach_mm = {m} leaves "
                    f"the limits {(llo, lhi)}"
                )
        for name in ("approach_mm", "speed_mm_s", "max_step_mm", "move_timeout_s", "max_time_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"RegistrationConfig.{name} must be positive, got {v!r}")
        if self.speed_mm_s > 30.0:
            raise ValueError("RegistrationConfig.speed_mm_s must be <= 30 (registration is slow)")
        if self.settle_s < 0 or self.max_rms_mm <= 0:
            raise ValueError("RegistrationConfig.settle_s must be >= 0 and max_rms_mm > 0")


# --- the rig: a robot, a frame source and a clock -----------------------------------------------
@dataclass
class Rig:
    """What ``collect`` drives. ``read()`` returns (rgb, height_mm or None, depth_mm or None,
    intrinsics or None); ``sleep(dt)`` lets time pass (the sim steps its physics)."""

    robot: Any  # deploy.core.interfaces.Robot
    read: Callable[[], tuple[np.ndarray, Any, Any, Any]]
    sleep: Callable[[float], None]
    now: Callable[[], float]
    prior: np.ndarray | None = None  # nominal board->pixel map, for the peg layout
    close: Callable[[], None] = lambda: None
    truth: Any = None  # the sim world, for measurements only; never read by the fit


def grid_points(cfg: RegistrationConfig) -> np.ndarray:
    xs = np.linspace(*cfg.x_mm, cfg.nx)
    ys = np.linspace(*cfg.y_mm, cfg.ny)
    rows = [[x, y] for j, y in enumerate(ys) for x in (xs if j % 2 == 0 else xs[::-1])]
    return np.array(rows, dtype=float)  # a serpentine: short moves between points


def _directions(n: int) -> np.ndarray:
    d = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)]
    return np.array(d if n == 4 else [d[0], d[2]])


class _Mover:
    """Moves the robot safely: split, bounded, timed, clipped moves refused."""

    def __init__(self, rig: Rig, cfg: RegistrationConfig) -> None:
        self.rig, self.cfg = rig, cfg
        self.t0 = rig.now()

    def _check_time(self) -> None:
        if self.rig.now() - self.t0 > self.cfg.max_time_s:
            raise RegistrationError(
                f"registration took longer than max_time_s = {self.cfg.max_time_s} s"
            )

    def go(self, xy: np.ndarray) -> None:
        cfg, robot = self.cfg, self.rig.robot
        x0, x1, y0, y1 = cfg.limits_mm
        if not (x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1):
            raise RegistrationError(f"target {tuple(np.round(xy, 2))} is outside limits_mm")
        cur = robot.commanded_pose().xy()
        dist = float(np.linalg.norm(xy - cur))
        n = max(1, math.ceil(dist / cfg.max_step_mm))
        for k in range(1, n + 1):
            p = cur + (xy - cur) * k / n
            want = Pose(float(p[0]), float(p[1]), cfg.roll)
            got = robot.move_to(want, speed=cfg.speed_mm_s)
            if math.hypot(got.x - want.x, got.y - want.y) > 1e-3:
                raise RegistrationError(
                    f"the robot clipped the target ({want.x:.2f}, {want.y:.2f}) to "
                    f"({got.x:.2f}, {got.y:.2f}): the grid leaves the robot's workspace"
                )
            self.wait()

    def wait(self) -> None:
        cfg, rig = self.cfg, self.rig
        start = rig.now()
        rig.sleep(0.02)
        while rig.robot.is_busy():
            if rig.now() - start > cfg.move_timeout_s:
                raise RegistrationError(
                    f"a move did not finish within move_timeout_s = {cfg.move_timeout_s} s"
                )
            rig.sleep(0.02)
        self._check_time()


def collect(
    rig: Rig, cfg: RegistrationConfig, progress: Callable[[int, int], None] | None = None
) -> dict:
    """Visit the grid; per arrival the encoder pose and the ball's pixel (NaN when not seen).
    Holds the robot on the way out, whatever happened."""
    pts = grid_points(cfg)
    dirs = _directions(cfg.approaches)
    enc = np.full((len(pts), len(dirs), 2), np.nan)
    px = np.full((len(pts), len(dirs), 2), np.nan)
    xyz = np.full((len(pts), len(dirs), 3), np.nan)
    truth = np.full((len(pts), len(dirs), 2), np.nan)
    mover = _Mover(rig, cfg)
    missed = 0
    try:
        for i, p in enumerate(pts):
            for j, d in enumerate(dirs):
                mover.go(p - d * cfg.approach_mm)
                mover.go(p)
                rig.sleep(cfg.settle_s)
                rgb, _, depth, intr = rig.read()
                e = rig.robot.encoder_pose()
                enc[i, j] = (e.x, e.y)
                if rig.truth is not None:
                    truth[i, j] = rig.truth.judge.tip_pose().xy()
                uv = cfg.detector.find(rgb)
                if uv is None:
                    missed += 1
                    log.warning("ball not seen at point %d, approach %d", i, j)
                    if missed > cfg.max_missed:
                        raise RegistrationError(
                            f"the ball was not seen at {missed} arrivals (max_missed = "
                            f"{cfg.max_missed}): check the marker, the light and detector colours"
                        )
                    continue
                px[i, j] = uv
                if depth is not None and intr is not None:
                    xyz[i, j] = _ball_xyz(uv, depth, intr)
            if progress is not None:
                progress(i + 1, len(pts))
    finally:
        rig.robot.hold()
    return {
        "grid": pts,
        "encoder": enc,
        "pixel": px,
        "xyz": xyz,
        "true_tip": truth,
        "missed": missed,
    }


def _ball_xyz(uv: tuple[float, float], depth: np.ndarray, intr: Any) -> np.ndarray:
    """The ball's visible surface point: the median depth in a 5x5 window at its centre."""
    u, v = int(round(uv[0])), int(round(uv[1]))
    win = np.asarray(depth[max(0, v - 2) : v + 3, max(0, u - 2) : u + 3], dtype=float)
    z = float(np.nanmedian(win)) if np.isfinite(win).any() else math.nan
    k = (intr.fx, intr.fy, intr.cx, intr.cy) if hasattr(intr, "fx") else tuple(intr)
    return backproject(np.array([uv]), z, k)[0] if math.isfinite(z) else np.full(3, np.nan)


def fit_samples(data: dict, cfg: RegistrationConfig, backend: str = "") -> Registration:
    """Average each point's arrivals, fit robot->pixel, refuse what is degenerate or poor."""
    enc, px = data["encoder"], data["pixel"]
    seen = np.isfinite(px).all(axis=2)
    keep = seen.sum(axis=1) == px.shape[1]  # all approaches seen: the dead band averages out
    if int(keep.sum()) < cfg.min_points:
        raise RegistrationError(
            f"only {int(keep.sum())} grid points had the ball seen from every direction "
            f"(min_points = {cfg.min_points})"
        )
    off = np.asarray(cfg.marker_offset_mm, dtype=float)
    src = np.nanmean(np.where(seen[..., None], enc, np.nan), axis=1)[keep] + off
    dst = np.nanmean(px, axis=1)[keep]
    try:
        fit = fit_affine_2d(src, dst, min_points=cfg.min_points)
    except DegenerateFit as e:
        raise RegistrationError(f"degenerate point set: {e}") from None
    scale = math.sqrt(abs(np.linalg.det(fit.matrix[:, :2])))
    rms_mm = fit.rms / scale
    if rms_mm > cfg.max_rms_mm:
        raise RegistrationError(
            f"residual RMS {rms_mm:.2f} mm ({fit.rms:.1f} px) over {fit.n} points is above "
            f"max_rms_mm = {cfg.max_rms_mm}: the robot or the camera moved, or the ball was "
            "mistaken"
        )
    cam_to_robot, rms3 = None, None
    xyz = data["xyz"]
    if np.isfinite(xyz).all(axis=2)[keep].all() and keep.any():
        robot3 = np.column_stack([src, np.zeros(len(src))])
        cam = np.nanmean(xyz, axis=1)[keep]
        try:
            r3 = fit_rigid_3d(cam, robot3)
        except DegenerateFit as e:
            raise RegistrationError(f"degenerate 3-D point set: {e}") from None
        cam_to_robot, rms3 = (r3.rotation, r3.translation), r3.rms
    return Registration(
        robot_to_px=fit.matrix,
        rms_px=fit.rms,
        rms_mm=rms_mm,
        points=fit.n,
        samples=int(seen.sum()),
        date=_dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
        backend=backend,
        camera_to_robot=cam_to_robot,
        rms_3d_mm=rms3,
        detail={"src_mm": src, "dst_px": dst, "residuals_px": fit.residuals, **data},
    )


def add_board_frame(reg: Registration, height: np.ndarray, prior: np.ndarray) -> Registration:
    """Add the board frame from the peg layout of one height image (``locate_board``)."""
    try:
        fit = locate_board(np.asarray(height, dtype=np.float32), prior, PerceptionConfig())
    except PerceptionError as e:
        raise RegistrationError(f"board frame: {e}") from None
    b2r = compose_affine(invert_affine(reg.robot_to_px), fit.board_to_px)
    return replace(
        reg, board_to_px=fit.board_to_px, board_residual_mm=fit.residual_mm, board_to_robot=b2r
    )


# --- backends -----------------------------------------------------------------------------------
def frame_parts(frame: Any) -> tuple[np.ndarray, Any, Any, Any]:
    """(rgb, height mm or None, depth mm or None, intrinsics or None) of any camera's frame:
    a ``deploy.vision.rgbd.HeightFrame`` carries all four, a colour frame the first only."""
    return (
        frame.rgb,
        getattr(frame, "height", None),
        getattr(frame, "depth_mm", None),
        getattr(frame, "intrinsics", None),
    )


def camera_rig(
    robot: Any,
    camera: Any,
    sleep: Callable[[float], None],
    now: Callable[[], float],
    close: Callable[[], None] = lambda: None,
    truth: Any = None,
) -> Rig:
    """The rig of a robot and a camera (connected): every backend's one way of reading
    frames, so the depth and intrinsics of an RGB-D camera reach the 3-D fit."""
    return Rig(
        robot=robot,
        read=lambda: frame_parts(camera.read()),
        sleep=sleep,
        now=now,
        prior=getattr(camera, "affine", None),
        close=close,
        truth=truth,
    )


def sim_rig(cfg: RegistrationConfig) -> Rig:
    """The simulator with the ball drawn on the shaft, read as an RGB-D camera (colour, depth
    along a pinhole's axis, intrinsics) as the dVRK's is."""
    import sim2d
    from deploy.rig.sim_dvrk import SimRgbdCamera
    from sim2d.render import Fiducial

    world = sim2d.PegWorld(cfg.instrument, seed=cfg.seed, camera=cfg.camera, depth=True)
    world.renderer.fiducial = Fiducial()
    camera = RgbdHeightCamera(SimRgbdCamera(world), world.camera.affine)
    return camera_rig(
        world.robot, camera, lambda dt: world.step_to(world.t + dt), lambda: world.t, truth=world
    )


def sim_dvrk_rig_for(rig: Any) -> Rig:
    """The rig ``register`` drives on a ``deploy.rig.sim_dvrk.SimDvrkRig``, built as the dVRK
    backend builds it (``camera_rig``): the adapter, the RGB-D camera seen through
    ``RgbdHeightCamera`` (colour, height above the fitted board plane, depth, intrinsics) and
    simulated time; the prior is the camera's nominal mapping (never the true one)."""
    camera = RgbdHeightCamera(rig.camera, rig.world.camera.affine)
    return camera_rig(rig.robot, camera, rig.clock.sleep, rig.clock.now)


def dvrk_rig(cfg: RegistrationConfig) -> Rig:
    """The dVRK through ``DvrkRobot`` and the configured camera (connected here)."""
    import time

    from deploy.rig.hardware import build_hardware

    robot, camera = build_hardware(cfg.hardware or HardwareConfig())
    robot.connect()
    try:
        camera.connect()
    except BaseException:
        robot.disconnect()
        raise

    def close() -> None:
        try:
            camera.disconnect()
        finally:
            robot.disconnect()

    return camera_rig(robot, camera, time.sleep, time.monotonic, close=close)


def register(
    cfg: RegistrationConfig,
    rig: Rig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Registration:
    """Run one registration (``rig`` injected by tests; else built from ``cfg.backend``), write
    ``cfg.out`` if given, and return the result."""
    rig = rig or (sim_rig(cfg) if cfg.backend == "sim" else dvrk_rig(cfg))
    try:
        _, height0, _, _ = rig.read()  # before moving: the tool is away from the grid
        data = collect(rig, cfg, progress)
    finally:
        rig.close()
    reg = fit_samples(data, cfg, cfg.backend)
    notes = []
    if height0 is not None and rig.prior is not None:
        reg = add_board_frame(reg, height0, rig.prior)
    else:
        notes.append("no height image: board frame not fitted")
    if reg.camera_to_robot is None:
        notes.append("no depth + intrinsics: 3-D camera_to_robot not fitted")
    reg = replace(reg, notes="; ".join(notes))
    if cfg.out is not None:
        write_registration(reg, cfg.out)
    return reg
