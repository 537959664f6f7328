"""Real RGB-D inputs: colour + depth + pinhole intrinsics, as one ``RgbdFrame``.

- ``RosRgbdCamera``: three ``sensor_msgs`` topics (Image colour, Image depth, CameraInfo) over
  ROS 2 (rclpy) or ROS 1 (rospy), imported only at ``connect()``; depth as ``16UC1`` (mm, 0 =
  no return) or ``32FC1`` (m, NaN or 0 = no return); colour and depth must be registered to
  each other (the same pixel grid, as the Zivid and RealSense drivers publish them when asked);
- ``RealSenseCamera``: ``pyrealsense2``, depth aligned to colour (``rs.align``);
- ``ZividCamera``: ``zivid`` 2.x, one 3-D capture per read (its XYZ image is kept as ``xyz_mm``).

Each library is imported lazily with an install hint when missing, and each reader takes a
``module`` argument so tests run it against a fake with the library's API (no hardware).

Frame: ``rgb`` uint8 (H, W, 3); ``depth_mm`` float32 (H, W) along the optical axis, NaN where
there is no return; ``intrinsics`` (fx, fy, cx, cy px, width, height); ``t`` (s, the capture time on the loop's
clock, ``time.monotonic``: the sensor's stamp mapped from its clock domain by
``deploy.vision.stamps``, else the arrival); ``seq``. ``height_image(frame,
camera_to_board)`` turns the depth into the board-frame height image ``deploy.vision.perception``
takes, once a registration has given the camera's pose over the board.
"""

from __future__ import annotations

import importlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from deploy.vision.camera import CameraError, RosSubscription, image_msg_to_rgb, ros_subscribe
from deploy.vision.stamps import StampMapper, realsense_stamp, ros_stamp

log = logging.getLogger(__name__)

ROS_HINT = (
    "install ROS 2 (rclpy, sensor_msgs) or ROS 1 (rospy, sensor_msgs) and source its "
    "setup.bash before starting ivs-deploy"
)
REALSENSE_HINT = "pip install pyrealsense2 (Intel RealSense SDK 2 wheels)"
ZIVID_HINT = "install the Zivid SDK 2.x, then pip install zivid (matching the SDK version)"


@dataclass(frozen=True)
class Intrinsics:
    fx: float  # px
    fy: float
    cx: float
    cy: float
    width: int
    height: int


@dataclass(frozen=True)
class RgbdFrame:
    rgb: np.ndarray  # uint8 (H, W, 3)
    depth_mm: np.ndarray  # float32 (H, W), NaN = no return
    intrinsics: Intrinsics
    t: float  # s
    seq: int
    xyz_mm: np.ndarray | None = None  # (H, W, 3) camera frame, where the sensor gives it


def depth_msg_to_mm(msg: Any) -> np.ndarray:
    """A depth ``sensor_msgs/Image`` as float32 mm, NaN where there is no return."""
    enc = str(msg.encoding).upper()
    kinds = {"16UC1": ("u2", 1.0), "MONO16": ("u2", 1.0), "32FC1": ("f4", 1000.0)}
    if enc not in kinds:
        raise CameraError(f"unsupported depth encoding {msg.encoding!r}; use 16UC1 or 32FC1")
    kind, to_mm = kinds[enc]
    dt = np.dtype(kind).newbyteorder(">" if getattr(msg, "is_bigendian", 0) else "<")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    buf = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    if buf.size < h * step or step < w * dt.itemsize:
        raise CameraError(f"depth message too short for {w}x{h} {enc}")
    rows = buf[: h * step].reshape(h, step)[:, : w * dt.itemsize]
    d = np.ascontiguousarray(rows).view(dt).reshape(h, w).astype(np.float32) * np.float32(to_mm)
    d[~np.isfinite(d) | (d <= 0)] = np.nan
    return d


def intrinsics_from_camera_info(msg: Any) -> Intrinsics:
    """``sensor_msgs/CameraInfo`` (ROS 1 ``K``, ROS 2 ``k``) -> ``Intrinsics``."""
    k = getattr(msg, "k", None)
    if k is None:
        k = getattr(msg, "K", None)
    k = np.asarray(k, dtype=float).ravel()
    if k.size != 9 or k[0] <= 0 or k[4] <= 0:
        raise CameraError("CameraInfo has no valid 3x3 camera matrix")
    return Intrinsics(
        float(k[0]), float(k[4]), float(k[2]), float(k[5]), int(msg.width), int(msg.height)
    )


def height_image(frame: RgbdFrame, camera_to_board: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Millimetres above the board plane per pixel (float32, NaN = no return), from the depth
    and a camera->board rigid transform (R, t mm): the image ``perceive_frame`` takes."""
    from deploy.vision.registration_fit import backproject

    k = frame.intrinsics
    h, w = frame.depth_mm.shape
    vs, us = np.mgrid[0:h, 0:w]
    uv = np.column_stack([us.ravel(), vs.ravel()]).astype(float)
    p = backproject(uv, frame.depth_mm.ravel(), (k.fx, k.fy, k.cx, k.cy))
    r, t = camera_to_board
    z = (p @ np.asarray(r, dtype=float).T + np.asarray(t, dtype=float))[:, 2]
    return z.reshape(h, w).astype(np.float32)


@dataclass(frozen=True)
class BoardPlane:
    """The board plane in the camera frame: height above it = ``normal . p + offset_mm``."""

    normal: np.ndarray  # (3,) unit, pointing towards the camera
    offset_mm: float
    inlier_fraction: float  # share of the sampled returns within the RANSAC distance


def fit_board_plane(
    frame: RgbdFrame,
    inlier_mm: float = 1.0,
    iterations: int = 200,
    samples: int = 4000,
    min_fraction: float = 0.3,
    seed: int = 0,
) -> BoardPlane:
    """The largest plane among the depth's returns (the board fills most of a top-down view):
    three-point RANSAC on ``samples`` random returns, then least squares on its inliers.
    Raises ``CameraError`` when fewer than ``min_fraction`` of the returns lie on it."""
    from deploy.vision.registration_fit import backproject

    k = frame.intrinsics
    ok = np.flatnonzero(np.isfinite(frame.depth_mm).ravel())
    if ok.size < 100:
        raise CameraError("the depth image has (almost) no returns: no board plane")
    rng = np.random.default_rng(seed)
    pick = rng.choice(ok, size=min(samples, ok.size), replace=False)
    w = frame.depth_mm.shape[1]
    uv = np.column_stack([pick % w, pick // w]).astype(float)
    p = backproject(uv, frame.depth_mm.ravel()[pick], (k.fx, k.fy, k.cx, k.cy))
    best = np.zeros(len(p), dtype=bool)
    for _ in range(iterations):
        a, b, c = p[rng.choice(len(p), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = float(np.linalg.norm(n))
        if norm < 1e-9:
            continue
        n /= norm
        inl = np.abs((p - a) @ n) < inlier_mm
        if inl.sum() > best.sum():
            best = inl
    q = p[best]
    if len(q) < 3 or best.mean() < min_fraction:
        raise CameraError(
            f"no board plane: the largest plane holds {100 * best.mean():.0f} % of the depth "
            f"returns (at least {100 * min_fraction:.0f} % needed)"
        )
    centre = q.mean(axis=0)
    n = np.linalg.svd(q - centre)[2][2]
    if n[2] > 0:  # the camera looks along +z: the side facing it has a negative z component
        n = -n
    return BoardPlane(n, float(-n @ centre), float(best.mean()))


@dataclass(frozen=True)
class HeightFrame:
    """An RGB-D frame as ``deploy.vision.perception`` takes it: colour and height above the board."""

    rgb: np.ndarray
    t: float
    seq: int
    height: np.ndarray  # float32 (H, W) mm above the board plane, NaN = no return
    # The depth and intrinsics the height came from: registration back-projects the ball's
    # pixel through them (the 3-D camera-to-robot fit); None where the source has none.
    depth_mm: np.ndarray | None = None
    intrinsics: Intrinsics | None = None


class RgbdHeightCamera:
    """An RGB-D reader seen as the trial's camera: ``read()`` gives ``HeightFrame``s (the
    height from the depth and the board plane, fitted on the first frame unless given) and
    ``world_to_pixel`` maps robot-frame mm through ``affine`` (a registration's
    ``robot_to_px``), which centres the servo's crops."""

    def __init__(self, reader: Any, affine: Any, plane: BoardPlane | None = None) -> None:
        from deploy.vision.camera import AffineMapping

        self.reader, self.plane = reader, plane
        self.mapping = AffineMapping(affine)
        self.affine = self.mapping.a.copy()
        self._ray_dot: np.ndarray | None = None
        self._last: HeightFrame | None = None

    def connect(self) -> None:
        self.reader.connect()

    def disconnect(self) -> None:
        self.reader.disconnect()

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        return self.mapping.world_to_pixel(xy)

    def pixel_to_world(self, uv: np.ndarray) -> np.ndarray:
        return self.mapping.pixel_to_world(uv)

    def colour(self) -> ColourView:
        """The same camera for the visual servo, which needs colour only: frames from the
        reader's ``read_rgb()`` where it has one (a 2-D capture is faster than a 3-D one),
        else from ``read()``."""
        return ColourView(self)

    def read(self) -> HeightFrame:
        f = self.reader.read()
        if self._last is not None and self._last.seq == f.seq:
            return self._last
        if self.plane is None:
            self.plane = fit_board_plane(f)
            log.info(
                "board plane: normal %s, %.1f %% of returns on it",
                np.round(self.plane.normal, 4),
                100 * self.plane.inlier_fraction,
            )
        if self._ray_dot is None or self._ray_dot.shape != f.depth_mm.shape:
            k = f.intrinsics
            h, w = f.depth_mm.shape
            vs, us = np.mgrid[0:h, 0:w]
            n = self.plane.normal
            self._ray_dot = (n[0] * (us - k.cx) / k.fx + n[1] * (vs - k.cy) / k.fy + n[2]).astype(
                np.float32
            )
        height = f.depth_mm * self._ray_dot + np.float32(self.plane.offset_mm)
        self._last = HeightFrame(
            f.rgb, f.t, f.seq, height.astype(np.float32), f.depth_mm, f.intrinsics
        )
        return self._last


class RosRgbdCamera:
    """The newest colour + depth pair (stamps within ``max_skew_s``) and the camera info."""

    def __init__(
        self,
        rgb_topic: str,
        depth_topic: str,
        info_topic: str,
        ros: str | None = None,
        max_skew_s: float = 0.05,
        timeout_s: float = 2.0,
        node_name: str = "ivs_rgbd",
        time_fn: Callable[[], float] = time.monotonic,
        wall_fn: Callable[[], float] = time.time,
    ) -> None:
        if ros not in (None, "ros1", "ros2"):
            raise ValueError("ros must be 'ros1', 'ros2' or None")
        self.topics = (rgb_topic, depth_topic, info_topic)
        self.ros, self.max_skew_s, self.timeout_s = ros, max_skew_s, timeout_s
        self.node_name, self._time = node_name, time_fn
        self._stamps = StampMapper(time_fn, wall_fn)  # ROS time (epoch) -> the loop clock
        self._lock = threading.Condition()
        self._rgb: tuple[float, np.ndarray] | None = None
        self._depth: tuple[float, np.ndarray] | None = None
        self._info: Intrinsics | None = None
        self._seq = 0
        self._shutdown: Callable[[], None] | None = None

    # callbacks (public so tests can feed messages)
    def on_rgb(self, msg: Any) -> None:
        self._put("_rgb", msg, image_msg_to_rgb)

    def on_depth(self, msg: Any) -> None:
        self._put("_depth", msg, depth_msg_to_mm)

    def on_info(self, msg: Any) -> None:
        try:
            info = intrinsics_from_camera_info(msg)
        except CameraError as e:
            log.error("dropping camera info: %s", e)
            return
        with self._lock:
            self._info = info
            self._lock.notify_all()

    def _put(self, slot: str, msg: Any, convert: Callable[[Any], np.ndarray]) -> None:
        try:
            img = convert(msg)
        except CameraError as e:
            log.error("dropping %s message: %s", slot[1:], e)
            return
        t = ros_stamp(msg)
        t = self._time() if t is None else self._stamps.from_epoch(t)
        with self._lock:
            setattr(self, slot, (t, img))
            self._seq += 1
            self._lock.notify_all()

    def read(self) -> RgbdFrame:
        """The newest matched pair; ``CameraError`` if none comes within ``timeout_s``."""
        end = time.monotonic() + self.timeout_s
        with self._lock:
            while True:
                ok = self._rgb and self._depth and self._info
                if ok and abs(self._rgb[0] - self._depth[0]) <= self.max_skew_s:
                    break
                left = end - time.monotonic()
                if left <= 0:
                    raise CameraError(
                        f"no colour + depth pair within {self.max_skew_s} s with camera info on "
                        f"{', '.join(self.topics)} after {self.timeout_s} s"
                    )
                self._lock.wait(left)
            (t, rgb), (_, depth), info = self._rgb, self._depth, self._info
        if rgb.shape[:2] != depth.shape:
            raise CameraError(f"colour {rgb.shape[:2]} and depth {depth.shape} are not registered")
        return RgbdFrame(rgb, depth, info, t, self._seq)

    def connect(self) -> None:
        errors = []
        for flavour in ("ros2", "ros1") if self.ros is None else (self.ros,):
            try:
                self._shutdown = ros_subscribe(flavour, self.node_name, self._callbacks(), "rgbd")
                return
            except ImportError as e:
                errors.append(f"{flavour}: {e}")
        raise CameraError(f"RosRgbdCamera needs ROS: {ROS_HINT} ({'; '.join(errors)})")

    def disconnect(self) -> None:
        if self._shutdown is not None:
            self._shutdown()
            self._shutdown = None

    def _callbacks(self) -> list[RosSubscription]:
        rgb, depth, info = self.topics
        return [
            (rgb, "Image", self.on_rgb, 2),
            (depth, "Image", self.on_depth, 2),
            (info, "CameraInfo", self.on_info, 2),
        ]


def _import(name: str, hint: str, module: Any) -> Any:
    if module is not None:
        return module
    try:
        return importlib.import_module(name)
    except ImportError as e:
        raise CameraError(f"{name} is not installed: {hint} ({e})") from None


class RealSenseCamera:
    """An Intel RealSense: colour (rgb8) and z16 depth aligned to colour, at ``fps``."""

    def __init__(
        self, width: int = 1280, height: int = 720, fps: int = 30, module: Any = None
    ) -> None:
        self.size, self.fps, self._module = (int(width), int(height)), int(fps), module
        self._pipe: Any = None
        self._seq = 0
        self.stamps = StampMapper()  # the frames' timestamp domain -> the loop clock

    def connect(self) -> None:
        rs = self._rs = _import("pyrealsense2", REALSENSE_HINT, self._module)
        cfg = rs.config()
        w, h = self.size
        cfg.enable_stream(rs.stream.depth, w, h, rs.format.z16, self.fps)
        cfg.enable_stream(rs.stream.color, w, h, rs.format.rgb8, self.fps)
        self._pipe = rs.pipeline()
        profile = self._pipe.start(cfg)
        self._scale_mm = 1000.0 * float(profile.get_device().first_depth_sensor().get_depth_scale())
        self._align = rs.align(rs.stream.color)

    def disconnect(self) -> None:
        if self._pipe is not None:
            self._pipe.stop()
            self._pipe = None

    def read(self) -> RgbdFrame:
        if self._pipe is None:
            raise CameraError("RealSenseCamera is not connected")
        frames = self._align.process(self._pipe.wait_for_frames())
        color, depth = frames.get_color_frame(), frames.get_depth_frame()
        if not color or not depth:
            raise CameraError("RealSense returned a frame set without colour or depth")
        rgb = np.ascontiguousarray(np.asanyarray(color.get_data())[..., :3], dtype=np.uint8)
        d = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(self._scale_mm)
        d[d <= 0] = np.nan
        k = color.profile.as_video_stream_profile().get_intrinsics()
        self._seq += 1
        intr = Intrinsics(
            float(k.fx), float(k.fy), float(k.ppx), float(k.ppy), int(k.width), int(k.height)
        )
        return RgbdFrame(rgb, d, intr, realsense_stamp(color, self.stamps), self._seq)


class ZividCamera:
    """A Zivid 2.x: one 3-D capture per read (XYZ in mm, NaN = no return, and RGBA)."""

    def __init__(self, module: Any = None) -> None:
        self._module = module
        self._camera: Any = None
        self._seq = 0

    def connect(self) -> None:
        zivid = self._zivid = _import("zivid", ZIVID_HINT, self._module)
        self._app = zivid.Application()
        self._camera = self._app.connect_camera()
        self._settings = zivid.Settings(acquisitions=[zivid.Settings.Acquisition()])
        cal = (
            importlib.import_module("zivid.experimental.calibration")
            if self._module is None
            else zivid.experimental.calibration
        )
        m = cal.intrinsics(self._camera).camera_matrix
        self._k = (float(m.fx), float(m.fy), float(m.cx), float(m.cy))

    def disconnect(self) -> None:
        if self._camera is not None:
            self._camera.disconnect()
            self._camera = None

    def read(self) -> RgbdFrame:
        if self._camera is None:
            raise CameraError("ZividCamera is not connected")
        t = time.monotonic()
        pc = self._camera.capture(self._settings).point_cloud()
        xyz = np.asarray(pc.copy_data("xyz"), dtype=np.float32)
        rgb = np.ascontiguousarray(np.asarray(pc.copy_data("rgba"))[..., :3], dtype=np.uint8)
        h, w = xyz.shape[:2]
        self._seq += 1
        return RgbdFrame(rgb, xyz[..., 2].copy(), Intrinsics(*self._k, w, h), t, self._seq, xyz)


class ColourView:
    """``RgbdHeightCamera.colour()``: colour frames and the same world->pixel map."""

    def __init__(self, camera: RgbdHeightCamera) -> None:
        self.camera = camera
        self._read = getattr(camera.reader, "read_rgb", None) or camera.reader.read

    def read(self) -> Any:
        return self._read()

    def disconnect(self) -> None:
        self.camera.disconnect()

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        return self.camera.world_to_pixel(xy)

    def pixel_to_world(self, uv: np.ndarray) -> np.ndarray:
        return self.camera.pixel_to_world(uv)


#: RGB-D camera specs (``KIND:SOURCE``) the dVRK backend opens through this module
RGBD_KINDS = ("realsense", "zivid", "rgbd")
RGBD_SPEC_HELP = (
    "RGB-D: realsense, zivid, or rgbd:COLOUR_TOPIC,DEPTH_TOPIC,INFO_TOPIC (ROS, registered depth)"
)


def open_rgbd(spec: str) -> RosRgbdCamera | RealSenseCamera | ZividCamera | None:
    """Build (not connect) the RGB-D reader a spec names, or None for a spec of another kind."""
    kind, _, source = str(spec).partition(":")
    kind = kind.strip().lower()
    if kind not in RGBD_KINDS:
        return None
    if kind == "realsense":
        return RealSenseCamera()
    if kind == "zivid":
        return ZividCamera()
    topics = [t.strip() for t in source.split(",")]
    if len(topics) != 3 or not all(t.startswith("/") for t in topics):
        raise ValueError(
            f"camera {spec!r}: rgbd needs three ROS topics, rgbd:/colour,/depth,/camera_info"
        )
    return RosRgbdCamera(*topics)
