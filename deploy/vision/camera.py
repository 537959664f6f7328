"""Top-down RGB cameras satisfying ``deploy.core.interfaces.Camera``.

- ``OpenCVCamera``: ``cv2.VideoCapture`` (a USB/UVC device, a video file or a stream URL) read in
  a background thread that keeps only the newest frame;
- ``RosImageCamera``: a ``sensor_msgs/Image`` topic through rclpy (ROS 2) or rospy (ROS 1),
  imported only when connected; the Zivid and most lab cameras publish one;
- ``PlaybackCamera``: the fake, playing back frames from a list, an array or a callable (for
  example one episode of a demo store, ``collect.playback.frames_from_demo_store``).

``open_camera(spec, cfg, clock)`` is the one factory: every tool names a camera by one
``KIND:SOURCE`` spec (``opencv:0``, ``opencv:/dev/video2``, ``opencv:rtsp://host/stream``,
``ros:/camera/image_raw``, ``fake``); see docs/CLI.md.

Every frame carries a timestamp on the loop's clock (``Clock``; ``time.monotonic`` by default)
taken when the frame reached us, and an increasing ``seq``; a frame that did not change has the
same ``seq``, which the control loop treats as stale. ``read()`` returns the newest frame, waiting
at most one frame period for a new one, and raises ``CameraError`` when there is none at all.

World->pixel mapping: a 2x3 affine ``[u, v] = A @ [x_mm, y_mm, 1]`` from ``CameraConfig``, fitted
once per setup (``fit_affine`` from three or more board points whose pixel positions you click).
"""

from __future__ import annotations

import importlib
import json
import logging
import math
import numbers
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deploy.core.clock import WallClock
from deploy.core.compat import tomllib
from deploy.core.files import read_regular_text
from deploy.core.interfaces import Clock, Frame
from deploy.vision.stamps import StampMapper, ros_stamp

log = logging.getLogger(__name__)

Affine = tuple[tuple[float, float, float], tuple[float, float, float]]


class CameraError(RuntimeError):
    """No frame could be read (device gone, playback ended, nothing received yet)."""


class CameraConfigError(ValueError):
    """A ``CameraConfig`` field (or camera config file) that cannot be used; the message names
    the file and the field."""


#: the largest magnitude of an affine entry (px per mm, px)
AFFINE_LIMIT = 1e5
#: the largest capture side (px), frame rate (Hz) and frame wait (s) a config may ask for
MAX_SIDE_PX = 16384
MAX_FPS = 1000.0
MAX_WAIT_S = 60.0


def _is_number(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _rows(value: Any, n: int, m: int) -> bool:
    seq = (list, tuple, np.ndarray)
    return (
        isinstance(value, seq)
        and len(value) == n
        and all(isinstance(r, seq) and len(r) == m for r in value)
    )


@dataclass(frozen=True)
class CameraConfig:
    """A camera's world->pixel mapping and capture settings. Every field is checked when the
    config is built (``CameraConfigError`` naming it): of its type (a bool or a string is not a
    number), finite and inside the range given here."""

    # [u, v] = A @ [x_mm, y_mm, 1]: a 2x3 matrix of numbers, each within +-1e5, whose 2x2 part
    # has an inverse
    affine: Affine = ((7.5, 0.0, 0.0), (0.0, 7.5, 0.0))
    width: int | None = None  # requested capture width: an integer in [1, 16384] px; None: default
    height: int | None = None  # requested capture height: as width
    fps: float | None = None  # requested frame rate, (0, 1000] Hz; also the read() wait (1 / fps)
    max_wait_s: float = 0.2  # read() waits at most this long for a first / new frame: (0, 60] s

    def __post_init__(self) -> None:
        if not _rows(self.affine, 2, 3):
            raise CameraConfigError(
                f"CameraConfig.affine must be a finite 2x3 matrix, got {_show(self.affine)}"
            )
        if not all(_is_number(v) for row in self.affine for v in row):
            raise CameraConfigError(
                f"CameraConfig.affine must be a 2x3 matrix of numbers, got {_show(self.affine)}"
            )
        a = np.asarray(self.affine, dtype=float)
        if not np.isfinite(a).all() or np.abs(a).max() > AFFINE_LIMIT:
            raise CameraConfigError(
                f"CameraConfig.affine must be a finite 2x3 matrix with entries within "
                f"+-{AFFINE_LIMIT:g}, got {_show(self.affine)}"
            )
        if not abs(np.linalg.det(a[:, :2])) >= 1e-9:
            raise CameraConfigError("CameraConfig.affine is singular (its 2x2 part has no inverse)")
        object.__setattr__(self, "affine", tuple(tuple(float(v) for v in row) for row in a))
        for name in ("width", "height"):
            v = getattr(self, name)
            if v is not None and (
                isinstance(v, (bool, np.bool_))
                or not isinstance(v, (int, np.integer))
                or not 1 <= v <= MAX_SIDE_PX
            ):
                raise CameraConfigError(
                    f"CameraConfig.{name} must be an integer in [1, {MAX_SIDE_PX}] px or None, "
                    f"got {_show(v)}"
                )
            if v is not None:
                object.__setattr__(self, name, int(v))
        if self.fps is not None:
            if not (_is_number(self.fps) and math.isfinite(self.fps) and 0 < self.fps <= MAX_FPS):
                raise CameraConfigError(
                    f"CameraConfig.fps must be a number in (0, {MAX_FPS:g}] Hz or None, "
                    f"got {_show(self.fps)}"
                )
            object.__setattr__(self, "fps", float(self.fps))
        w = self.max_wait_s
        if not (_is_number(w) and math.isfinite(w) and 0 < w <= MAX_WAIT_S):
            raise CameraConfigError(
                f"CameraConfig.max_wait_s must be a number in (0, {MAX_WAIT_S:g}] s, got {_show(w)}"
            )
        object.__setattr__(self, "max_wait_s", float(w))

    @property
    def frame_wait_s(self) -> float:
        """How long read() waits for a new frame: one frame period, at most ``max_wait_s``."""
        return min(self.max_wait_s, 1.0 / self.fps) if self.fps else self.max_wait_s

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "camera config") -> CameraConfig:
        if not isinstance(d, dict):
            raise CameraConfigError(f"{where}: expected a table of CameraConfig fields")
        known = {"affine", "width", "height", "fps", "max_wait_s"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise CameraConfigError(
                f"{where}: unknown field(s) {unknown}; allowed: {sorted(known)}"
            )
        try:
            return cls(**d)
        except (TypeError, ValueError) as e:
            raise CameraConfigError(f"{where}: {e}") from None


def load_camera_config(path: str | Path) -> CameraConfig:
    """Read a ``CameraConfig`` from a TOML or JSON file; errors name the file and the field.
    A registration TOML (a ``[registration]`` table, written by ``ivs-deploy register``) gives
    its ``robot_to_px`` as the affine. A path that is not a regular file (a FIFO, a directory,
    a device) is refused at once (``OSError`` naming it)."""
    p = Path(path)
    text = read_regular_text(p, what="camera config")
    try:
        d = json.loads(text) if p.suffix == ".json" else tomllib.loads(text)
    except ValueError as e:  # JSONDecodeError and TOMLDecodeError are ValueErrors
        kind = "JSON" if p.suffix == ".json" else "TOML"
        raise CameraConfigError(f"{p}: not valid {kind} ({' '.join(str(e).split())})") from None
    if isinstance(d, dict) and "registration" in d:
        from deploy.vision.registration import load_registration

        return CameraConfig(affine=load_registration(p).robot_to_px)
    return CameraConfig.from_dict(d, where=str(p))


def fit_affine(world_mm: np.ndarray, pixels: np.ndarray) -> Affine:
    """Least-squares 2x3 affine from >= 3 corresponding (x, y) mm and (u, v) px points."""
    w = np.asarray(world_mm, dtype=float).reshape(-1, 2)
    p = np.asarray(pixels, dtype=float).reshape(-1, 2)
    if len(w) < 3 or len(w) != len(p):
        raise ValueError("fit_affine needs at least 3 matching point pairs")
    x = np.hstack([w, np.ones((len(w), 1))])
    a, *_ = np.linalg.lstsq(x, p, rcond=None)
    m = a.T
    return (tuple(m[0].tolist()), tuple(m[1].tolist()))  # type: ignore[return-value]


class AffineMapping:
    """World (mm) <-> pixel (u, v) through a 2x3 affine."""

    def __init__(self, affine: Affine) -> None:
        self.a = np.asarray(affine, dtype=float)
        self._inv = np.linalg.inv(self.a[:, :2])

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=float)
        return xy @ self.a[:, :2].T + self.a[:, 2]

    def pixel_to_world(self, uv: np.ndarray) -> np.ndarray:
        uv = np.asarray(uv, dtype=float)
        return (uv - self.a[:, 2]) @ self._inv.T


class MappedCamera:
    """Any camera with its world->pixel mapping replaced by ``affine`` (a registered map).

    ``read`` and every other attribute pass through to the wrapped camera; only
    ``world_to_pixel`` / ``pixel_to_world`` (which centre the servo's crops) change. Used when a
    registration (``ivs-deploy register``) gives a better map than the camera's own."""

    def __init__(self, camera: Any, affine: Any) -> None:
        self.inner = camera
        self.mapping = AffineMapping(affine)
        self.affine = self.mapping.a.copy()

    def read(self) -> Any:
        return self.inner.read()

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        return self.mapping.world_to_pixel(xy)

    def pixel_to_world(self, uv: np.ndarray) -> np.ndarray:
        return self.mapping.pixel_to_world(uv)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


class _Newest:
    """The newest frame, shared between a producer thread and ``read()``."""

    def __init__(self, clock: Clock, cfg: CameraConfig) -> None:
        self._clock = clock
        self._cfg = cfg
        self._cond = threading.Condition()
        self._frame: Frame | None = None
        self._seq = 0
        self._last_read = -1
        self.error: str | None = None

    def put(self, rgb: np.ndarray, t: float | None = None) -> None:
        """A new frame captured at ``t`` on the loop clock (None: now, on arrival)."""
        t = self._clock.now() if t is None else t
        with self._cond:
            self._seq += 1
            self._frame = Frame(rgb, t, self._seq)
            self._cond.notify_all()

    def fail(self, message: str) -> None:
        with self._cond:
            self.error = message
            self._cond.notify_all()

    def get(self, name: str) -> Frame:
        with self._cond:
            if self._frame is None or self._frame.seq <= self._last_read:
                self._cond.wait_for(
                    lambda: (
                        self.error is not None
                        or (self._frame is not None and self._frame.seq > self._last_read)
                    ),
                    timeout=self._cfg.frame_wait_s if self._frame else self._cfg.max_wait_s,
                )
            if self._frame is None:
                raise CameraError(f"{name}: no frame received ({self.error or 'nothing yet'})")
            self._last_read = self._frame.seq
            return self._frame  # may be the previous frame again: the loop sees a stale seq


class _CameraBase:
    """world_to_pixel and the context-manager protocol, shared by the cameras here."""

    def __init__(self, cfg: CameraConfig, clock: Clock | None) -> None:
        self.cfg = cfg
        self.clock = clock or WallClock()
        self.mapping = AffineMapping(cfg.affine)

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        return self.mapping.world_to_pixel(xy)

    def pixel_to_world(self, uv: np.ndarray) -> np.ndarray:
        return self.mapping.pixel_to_world(uv)

    def connect(self) -> None:  # pragma: no cover - overridden
        pass

    def disconnect(self) -> None:  # pragma: no cover - overridden
        pass

    def __enter__(self) -> Any:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()


class OpenCVCamera(_CameraBase):
    """``cv2.VideoCapture`` read continuously in a thread; ``read()`` gives the newest frame.

    Args:
        source: device index, video file or stream URL.
        cfg: affine and capture settings.
        clock: timestamps frames (the control loop's clock).
        capture_factory: ``source -> capture`` with ``isOpened/read/set/release`` (default
            ``cv2.VideoCapture``); tests pass a fake.
    """

    def __init__(
        self,
        source: int | str = 0,
        cfg: CameraConfig = CameraConfig(),
        clock: Clock | None = None,
        capture_factory: Callable[[int | str], Any] | None = None,
    ) -> None:
        super().__init__(cfg, clock)
        self.source = source
        self._factory = capture_factory
        self._cap: Any = None
        self._cv2: Any = None
        self._newest = _Newest(self.clock, cfg)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.read_failures = 0

    def connect(self) -> None:
        self._cv2 = importlib.import_module("cv2")
        factory = self._factory or self._cv2.VideoCapture
        self._cap = factory(self.source)
        if not self._cap.isOpened():
            raise CameraError(f"OpenCV cannot open camera source {self.source!r}")
        props = (
            (self._cv2.CAP_PROP_FRAME_WIDTH, self.cfg.width),
            (self._cv2.CAP_PROP_FRAME_HEIGHT, self.cfg.height),
            (self._cv2.CAP_PROP_FPS, self.cfg.fps),
        )
        for prop, value in props:
            if value is not None:
                self._cap.set(prop, value)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="opencv-camera", daemon=True)
        self._thread.start()
        log.info("OpenCV camera %r opened", self.source)

    def disconnect(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def read(self) -> Frame:
        if self._thread is None:
            raise CameraError("OpenCVCamera is not connected; call connect() first")
        return self._newest.get(f"camera {self.source!r}")

    def _run(self) -> None:
        failures_in_row = 0
        while not self._stop.is_set():
            ok, bgr = self._cap.read()
            if not ok or bgr is None:
                self.read_failures += 1
                failures_in_row += 1
                if failures_in_row == 50:
                    log.error("camera %r: 50 failed reads in a row", self.source)
                    self._newest.fail("capture keeps failing")
                self._stop.wait(0.01)
                continue
            failures_in_row = 0
            if bgr.ndim == 2:
                bgr = np.repeat(bgr[..., None], 3, axis=2)
            self._newest.put(np.ascontiguousarray(bgr[..., 2::-1]))  # BGR(A) -> RGB


def image_msg_to_rgb(msg: Any) -> np.ndarray:
    """A ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) as uint8 (H, W, 3) RGB."""
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
    enc = str(msg.encoding).lower()
    if enc not in channels:
        raise CameraError(
            f"unsupported image encoding {msg.encoding!r}; use one of {list(channels)}"
        )
    c = channels[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    buf = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    if buf.size < h * step or step < w * c:
        raise CameraError(f"image message too short for {w}x{h} {enc}")
    img = buf[: h * step].reshape(h, step)[:, : w * c].reshape(h, w, c)
    if enc == "mono8":
        return np.repeat(img, 3, axis=2)
    if enc.startswith("bgr"):
        img = img[..., 2::-1]
    return np.ascontiguousarray(img[..., :3])


class RosImageCamera(_CameraBase):
    """The newest image of a ``sensor_msgs/Image`` topic, over ROS 2 (rclpy) or ROS 1 (rospy).

    Args:
        topic: e.g. "/zivid/color/image_color".
        ros: "ros2", "ros1" or None (try rclpy, then rospy).
        node_name: node created for the subscription.
    """

    def __init__(
        self,
        topic: str,
        cfg: CameraConfig = CameraConfig(),
        clock: Clock | None = None,
        ros: str | None = None,
        node_name: str = "ivs_camera",
    ) -> None:
        super().__init__(cfg, clock)
        if ros not in (None, "ros1", "ros2"):
            raise ValueError("ros must be 'ros1', 'ros2' or None")
        self.topic = topic
        self.ros = ros
        self.node_name = node_name
        self._newest = _Newest(self.clock, cfg)
        self._stamps = StampMapper(self.clock.now)
        self._handle: Any = None
        self._shutdown: Callable[[], None] | None = None

    def connect(self) -> None:
        errors = []
        for flavour in ("ros2", "ros1") if self.ros is None else (self.ros,):
            try:
                self._shutdown = ros_subscribe(
                    flavour, self.node_name, [(self.topic, "Image", self.on_image, 1)], "camera"
                )
                log.info("subscribed to %s over %s", self.topic, flavour)
                return
            except ImportError as e:
                errors.append(f"{flavour}: {e}")
        raise CameraError(
            "RosImageCamera needs ROS: install ROS 2 (rclpy, sensor_msgs) or ROS 1 (rospy, "
            "sensor_msgs) and source its setup.bash before starting ivs-deploy ("
            + "; ".join(errors)
            + ")"
        )

    def disconnect(self) -> None:
        if self._shutdown is not None:
            self._shutdown()
            self._shutdown = None

    def read(self) -> Frame:
        return self._newest.get(f"topic {self.topic}")

    def on_image(self, msg: Any) -> None:
        """Subscription callback (public so tests can feed messages)."""
        try:
            rgb = image_msg_to_rgb(msg)
        except CameraError as e:
            log.error("dropping image from %s: %s", self.topic, e)
            return
        stamp = ros_stamp(msg)  # ROS time (the epoch) -> the loop clock
        self._newest.put(rgb, None if stamp is None else self._stamps.from_epoch(stamp))


class PlaybackCamera(_CameraBase):
    """A fake camera that plays back frames.

    Args:
        source: a sequence of items, an array (T, H, W, 3), or a callable ``i -> item`` that
            raises IndexError past the end. An item is an RGB uint8 array (stamped now, next
            seq), a ready ``Frame`` (returned as is: lets tests craft stale frames) or None
            (a missing frame: ``read`` raises ``CameraError``).
        fps: None plays one item per ``read``; a rate ties the item to the clock
            (index = floor((now - t0) * fps)), so reading faster than fps repeats a seq.
        loop: start over at the end instead of raising ``CameraError``.
    """

    def __init__(
        self,
        source: Sequence[Any] | np.ndarray | Callable[[int], Any],
        cfg: CameraConfig = CameraConfig(),
        clock: Clock | None = None,
        fps: float | None = None,
        loop: bool = False,
    ) -> None:
        super().__init__(cfg, clock)
        self._source = source
        self._fps = fps
        self._loop = loop
        self._t0: float | None = None
        self.reads = 0  # read() calls so far

    def connect(self) -> None:
        self._t0 = self.clock.now()

    def disconnect(self) -> None:
        pass

    def _length(self) -> int | None:
        return None if callable(self._source) else len(self._source)

    def _item(self, i: int) -> Any:
        n = self._length()
        if n is not None:
            if n == 0:
                raise CameraError("playback source is empty")
            if i >= n:
                if not self._loop:
                    raise CameraError(f"playback ended after {n} frames")
                i %= n
            return self._source[i]  # type: ignore[index]
        try:
            return self._source(i)  # type: ignore[operator]
        except IndexError as e:
            raise CameraError(f"playback ended at frame {i}") from e

    def read(self) -> Frame:
        now = self.clock.now()
        self.reads += 1
        if self._fps is None:
            i = self.reads - 1
        else:
            if self._t0 is None:
                self._t0 = now
            i = int(math.floor((now - self._t0) * self._fps + 1e-9))
        item = self._item(i)
        if item is None:
            raise CameraError(f"frame {i} is missing")
        if isinstance(item, Frame):
            return item
        rgb = np.asarray(item)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise CameraError(f"frame {i} is not uint8 (H, W, 3): {rgb.dtype} {rgb.shape}")
        t = now if self._fps is None else self._t0 + i / self._fps  # type: ignore[operator]
        return Frame(rgb, t, i + 1)


CAMERA_KINDS = ("opencv", "ros", "fake")
CAMERA_SPEC_HELP = (
    "camera as KIND:SOURCE: opencv:<device index|file|URL>, ros:<sensor_msgs/Image topic>, "
    "or fake (grey frames, for dry runs)"
)


@dataclass(frozen=True)
class CameraSpec:
    """Which camera to open: ``kind`` in ``CAMERA_KINDS`` and its ``source``."""

    kind: str  # "opencv" | "ros" | "fake"
    source: str = ""  # opencv: device index, file or URL; ros: topic; fake: "WxH" or ""

    @classmethod
    def parse(cls, text: str) -> CameraSpec:
        """``"opencv:0"`` -> CameraSpec("opencv", "0"); raises ValueError naming the problem."""
        kind, _, source = str(text).partition(":")
        kind = kind.strip().lower()
        if kind not in CAMERA_KINDS:
            raise ValueError(f"camera {text!r}: kind must be one of {list(CAMERA_KINDS)}")
        if kind in ("opencv", "ros") and not source:
            example = "opencv:0" if kind == "opencv" else "ros:/camera/image_raw"
            raise ValueError(f"camera {text!r}: {kind} needs a source, e.g. {example}")
        if kind == "ros" and not source.startswith("/"):
            raise ValueError(f"camera {text!r}: a ROS topic starts with '/'")
        return cls(kind, source)

    def __str__(self) -> str:
        return f"{self.kind}:{self.source}" if self.source else self.kind


def _fake_frames(source: str) -> Callable[[int], np.ndarray]:
    w, h = 640, 480
    if source:
        try:
            w, h = (int(v) for v in source.lower().split("x"))
        except ValueError as e:
            raise ValueError(f"camera fake:{source}: size must be WIDTHxHEIGHT") from e
    frame = np.full((h, w, 3), 96, dtype=np.uint8)
    return lambda i: frame


def open_camera(
    spec: str | CameraSpec, cfg: CameraConfig = CameraConfig(), clock: Clock | None = None
) -> OpenCVCamera | RosImageCamera | PlaybackCamera:
    """Build (not connect) the camera a ``KIND:SOURCE`` spec names; use it as a context manager."""
    s = spec if isinstance(spec, CameraSpec) else CameraSpec.parse(spec)
    if s.kind == "opencv":
        return OpenCVCamera(int(s.source) if s.source.isdigit() else s.source, cfg, clock)
    if s.kind == "ros":
        return RosImageCamera(s.source, cfg, clock)
    return PlaybackCamera(_fake_frames(s.source), cfg, clock)


#: (topic, sensor_msgs message type name, callback, queue length)
RosSubscription = tuple[str, str, Callable[[Any], None], int]


def ros_subscribe(
    flavour: str, node_name: str, subs: list[RosSubscription], name: str
) -> Callable[[], None]:
    """Subscribe to ``subs`` over ROS 2 (``flavour`` "ros2", spun on a daemon thread called
    ``ros2-<name>``) or ROS 1 ("ros1"); return the function that undoes it. Raises ImportError
    when that ROS is not installed. The one ROS subscription code of the camera readers."""
    if flavour == "ros2":
        rclpy = importlib.import_module("rclpy")
        msgs = importlib.import_module("sensor_msgs.msg")
        executors = importlib.import_module("rclpy.executors")
        if not rclpy.ok():
            rclpy.init()
        node = rclpy.create_node(node_name)
        for topic, kind, cb, queue in subs:
            node.create_subscription(getattr(msgs, kind), topic, cb, queue)
        executor = executors.SingleThreadedExecutor()
        executor.add_node(node)
        threading.Thread(target=executor.spin, name=f"ros2-{name}", daemon=True).start()

        def shutdown() -> None:
            executor.shutdown()
            node.destroy_node()

        return shutdown
    rospy = importlib.import_module("rospy")
    msgs = importlib.import_module("sensor_msgs.msg")
    if not rospy.core.is_initialized():
        rospy.init_node(node_name, anonymous=True, disable_signals=True)
    handles = [
        rospy.Subscriber(topic, getattr(msgs, kind), cb, queue_size=queue, buff_size=2**24)
        for topic, kind, cb, queue in subs
    ]
    return lambda: [h.unregister() for h in handles]
