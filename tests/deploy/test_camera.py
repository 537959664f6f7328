"""Cameras: the affine mapping, playback (the fake), OpenCV capture, ROS image conversion."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from deploy.core.clock import FakeClock
from deploy.core.interfaces import Camera, Frame, Pose
from deploy.policy.onnx_policy import vote
from deploy.policy.servo import ServoConfig, run_correction
from deploy.vision.camera import (
    AffineMapping,
    CameraConfig,
    CameraError,
    OpenCVCamera,
    PlaybackCamera,
    RosImageCamera,
    fit_affine,
    image_msg_to_rgb,
    load_camera_config,
)

AFFINE = ((7.4, 0.3, 12.0), (-0.2, 7.6, 40.0))


def img(value: int, h: int = 6, w: int = 8) -> np.ndarray:
    return np.full((h, w, 3), value, dtype=np.uint8)


# --- config and mapping -----------------------------------------------------------------------


def test_affine_round_trip_and_fit() -> None:
    m = AffineMapping(AFFINE)
    xy = np.array([[0.0, 0.0], [101.4, 63.0], [12.5, 13.75]])
    uv = m.world_to_pixel(xy)
    assert uv.shape == (3, 2)
    np.testing.assert_allclose(uv[0], [12.0, 40.0])
    np.testing.assert_allclose(m.pixel_to_world(uv), xy, atol=1e-9)
    np.testing.assert_allclose(m.world_to_pixel(xy[1]), uv[1])  # a single point works too
    fitted = fit_affine(xy, uv)
    np.testing.assert_allclose(np.array(fitted), np.array(AFFINE), atol=1e-9)
    with pytest.raises(ValueError, match="at least 3"):
        fit_affine(xy[:2], uv[:2])


def test_config_validation_and_files(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="2x3"):
        CameraConfig(affine=((1.0, 0.0), (0.0, 1.0)))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="singular"):
        CameraConfig(affine=((1.0, 1.0, 0.0), (1.0, 1.0, 0.0)))
    with pytest.raises(ValueError, match="fps"):
        CameraConfig(fps=0.0)
    toml = tmp_path / "cam.toml"
    toml.write_text("affine = [[7.4, 0.3, 12.0], [-0.2, 7.6, 40.0]]\nfps = 30.0\n")
    cfg = load_camera_config(toml)
    assert cfg.affine == AFFINE and cfg.fps == 30.0
    assert cfg.frame_wait_s == pytest.approx(1 / 30)
    js = tmp_path / "cam.json"
    js.write_text('{"affine": [[7.4, 0.3, 12.0], [-0.2, 7.6, 40.0]], "zoom": 2}')
    with pytest.raises(ValueError, match=r"cam.json: unknown field\(s\) \['zoom'\]"):
        load_camera_config(js)


# --- playback (the fake camera) ---------------------------------------------------------------


def test_playback_list_one_frame_per_read() -> None:
    clock = FakeClock(3.0)
    stale = Frame(img(9), 0.0, 1)
    cam = PlaybackCamera([img(1), img(2), None, stale], CameraConfig(affine=AFFINE), clock)
    assert isinstance(cam, Camera)
    with cam:
        f1 = cam.read()
        clock.advance(0.1)
        f2 = cam.read()
        assert (f1.seq, f2.seq) == (1, 2) and f2.t == pytest.approx(3.1)
        assert f2.rgb[0, 0, 0] == 2
        with pytest.raises(CameraError, match="frame 2 is missing"):
            cam.read()
        assert cam.read() is stale  # ready-made frames pass through untouched
        with pytest.raises(CameraError, match="playback ended after 4 frames"):
            cam.read()
    np.testing.assert_allclose(cam.world_to_pixel(np.zeros(2)), [12.0, 40.0])


def test_playback_array_loop_and_callable() -> None:
    frames = np.stack([img(i) for i in range(3)])
    cam = PlaybackCamera(frames, loop=True, clock=FakeClock())
    assert [int(cam.read().rgb[0, 0, 0]) for _ in range(5)] == [0, 1, 2, 0, 1]

    def source(i: int) -> np.ndarray:
        if i >= 2:
            raise IndexError(i)
        return img(10 + i)

    cam = PlaybackCamera(source, clock=FakeClock())
    assert cam.read().rgb[0, 0, 0] == 10 and cam.read().rgb[0, 0, 0] == 11
    with pytest.raises(CameraError, match="ended"):
        cam.read()
    with pytest.raises(CameraError, match="not uint8"):
        PlaybackCamera([np.zeros((4, 4, 3), np.float32)]).read()


def test_playback_at_a_frame_rate_repeats_seq() -> None:
    clock = FakeClock(0.0)
    cam = PlaybackCamera(np.stack([img(i) for i in range(10)]), clock=clock, fps=5.0)
    cam.connect()
    seqs = []
    for _ in range(6):
        seqs.append(cam.read().seq)
        clock.advance(0.1)
    assert seqs == [1, 1, 2, 2, 3, 3]


def test_servo_holds_on_a_slow_playback_camera() -> None:
    """A 5 fps camera under a 10 Hz loop: every other frame is stale and held on."""
    clock = FakeClock(0.0)
    cam = PlaybackCamera(np.stack([img(i) for i in range(50)]), clock=clock, fps=5.0)  # distinct
    cam.connect()

    class Robot:
        pose = Pose(10.0, 10.0)
        moves = 0

        def move_to(self, pose, speed=None):
            Robot.moves += 1
            Robot.pose = pose
            return pose

        def hold(self):
            pass

        def commanded_pose(self):
            return Robot.pose

    class Pol:
        def query(self, crop, subtask):
            return vote(np.tile([0.1, 0.0], (4, 1)), np.zeros(4), 0.7, 3)

    cfg = ServoConfig(time_limit_s=1.0)
    res = run_correction(Robot(), cam, Pol(), lambda r, c: r, (0, 0), "pick", clock=clock, cfg=cfg)
    assert res.faults["stale_frame"] == 5 and res.updates == 5 and Robot.moves == 5


# --- OpenCV capture ---------------------------------------------------------------------------


class FakeCapture:
    """cv2.VideoCapture look-alike producing BGR frames with an increasing blue value."""

    def __init__(self, source, opened: bool = True, fail: bool = False) -> None:
        self.opened, self.fail = opened, fail
        self.i = 0
        self.props: dict = {}
        self.released = False

    def isOpened(self) -> bool:  # noqa: N802
        return self.opened

    def set(self, prop, value) -> bool:
        self.props[prop] = value
        return True

    def read(self):
        time.sleep(0.002)
        if self.fail:
            return False, None
        self.i += 1
        frame = np.zeros((4, 5, 3), np.uint8)
        frame[..., 0] = self.i % 256  # blue in BGR
        frame[..., 2] = 200  # red
        return True, frame

    def release(self) -> None:
        self.released = True


def test_opencv_camera_keeps_newest_frame() -> None:
    caps: list[FakeCapture] = []

    def factory(src):
        caps.append(FakeCapture(src))
        return caps[-1]

    cam = OpenCVCamera(0, CameraConfig(width=5, height=4, fps=100.0), capture_factory=factory)
    with pytest.raises(CameraError, match="not connected"):
        cam.read()
    with cam:
        f1 = cam.read()
        time.sleep(0.03)
        f2 = cam.read()
        assert f2.seq > f1.seq + 1  # frames in between were dropped, the newest kept
        assert f2.t > f1.t
        assert f2.rgb.shape == (4, 5, 3) and f2.rgb[0, 0, 0] == 200  # BGR -> RGB
        assert len(caps[0].props) == 3
    assert caps[0].released


def test_opencv_camera_errors() -> None:
    with pytest.raises(CameraError, match="cannot open"):
        OpenCVCamera("nope", capture_factory=lambda s: FakeCapture(s, opened=False)).connect()
    cam = OpenCVCamera(
        0, CameraConfig(max_wait_s=0.05), capture_factory=lambda s: FakeCapture(s, fail=True)
    )
    with cam, pytest.raises(CameraError, match="no frame received"):
        cam.read()


def test_opencv_camera_reads_a_video_file(tmp_path: Path) -> None:
    cv2 = pytest.importorskip("cv2")
    path = str(tmp_path / "clip.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 24))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG")
    for _ in range(30):
        writer.write(np.full((24, 32, 3), (0, 0, 255), np.uint8))  # pure red in BGR
    writer.release()
    with OpenCVCamera(path) as cam:
        f = cam.read()
    assert f.rgb.shape == (24, 32, 3) and f.rgb[..., 0].mean() > 200 and f.rgb[..., 2].mean() < 50


# --- ROS image topics -------------------------------------------------------------------------


def msg(data: np.ndarray, encoding: str, pad: int = 0) -> SimpleNamespace:
    h, w = data.shape[:2]
    c = 1 if data.ndim == 2 else data.shape[2]
    rows = np.zeros((h, w * c + pad), np.uint8)
    rows[:, : w * c] = data.reshape(h, w * c)
    return SimpleNamespace(
        height=h, width=w, step=w * c + pad, encoding=encoding, data=rows.tobytes()
    )


def test_image_msg_conversion() -> None:
    rgb = np.random.default_rng(0).integers(0, 255, (3, 4, 3), dtype=np.uint8)
    np.testing.assert_array_equal(image_msg_to_rgb(msg(rgb, "rgb8")), rgb)
    np.testing.assert_array_equal(image_msg_to_rgb(msg(rgb[..., ::-1], "bgr8", pad=4)), rgb)
    rgba = np.concatenate([rgb, np.full((3, 4, 1), 255, np.uint8)], axis=2)
    np.testing.assert_array_equal(image_msg_to_rgb(msg(rgba, "rgba8")), rgb)
    mono = rgb[..., 0]
    assert image_msg_to_rgb(msg(mono, "mono8")).shape == (3, 4, 3)
    with pytest.raises(CameraError, match="unsupported image encoding"):
        image_msg_to_rgb(msg(rgb, "16UC1"))


def test_ros_camera_without_ros_says_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("rclpy", "rospy", "sensor_msgs", "sensor_msgs.msg"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(CameraError, match="install ROS 2 \\(rclpy, sensor_msgs\\) or ROS 1"):
        RosImageCamera("/camera/image").connect()
    with pytest.raises(ValueError):
        RosImageCamera("/x", ros="ros3")


def test_ros_camera_callback_and_read() -> None:
    cam = RosImageCamera("/camera/image", CameraConfig(max_wait_s=0.05), clock=FakeClock(1.0))
    with pytest.raises(CameraError, match="no frame received"):
        cam.read()
    rgb = np.full((3, 4, 3), 7, np.uint8)
    cam.on_image(msg(rgb, "rgb8"))
    cam.on_image(SimpleNamespace(height=3, width=4, step=12, encoding="yuv", data=b""))  # dropped
    f = cam.read()
    assert f.seq == 1 and f.t == 1.0 and f.rgb[0, 0, 0] == 7
    assert cam.read().seq == 1  # nothing new: the same frame again (the loop sees it stale)
    # a frame arriving while read() waits is returned at once
    threading.Timer(0.01, cam.on_image, args=(msg(rgb, "rgb8"),)).start()
    assert cam.read().seq == 2


def test_one_camera_spec_opens_every_kind() -> None:
    from deploy.vision.camera import CameraSpec, OpenCVCamera, RosImageCamera, open_camera

    assert CameraSpec.parse("opencv:0") == CameraSpec("opencv", "0")
    assert str(CameraSpec.parse("ros:/camera/image_raw")) == "ros:/camera/image_raw"
    cam = open_camera("opencv:rtsp://host/stream")
    assert isinstance(cam, OpenCVCamera) and cam.source == "rtsp://host/stream"
    assert isinstance(open_camera("opencv:2"), OpenCVCamera) and open_camera("opencv:2").source == 2
    assert isinstance(open_camera("ros:/zivid/image"), RosImageCamera)
    with open_camera("fake:32x24") as fake:
        assert fake.read().rgb.shape == (24, 32, 3)
    for bad, why in [("usb:0", "kind must be"), ("ros:topic", "starts with '/'"),
                     ("opencv", "needs a source"), ("fake:big", "WIDTHxHEIGHT")]:  # fmt: skip
        with pytest.raises(ValueError, match=why):
            open_camera(bad)
