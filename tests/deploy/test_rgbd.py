"""RGB-D readers against fakes that mimic each library's API (no hardware, no ROS)."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
import pytest

from deploy.vision.camera import CameraError
from deploy.vision.registration_fit import project
from deploy.vision.rgbd import (
    RealSenseCamera,
    RgbdFrame,
    RosRgbdCamera,
    ZividCamera,
    depth_msg_to_mm,
    height_image,
    intrinsics_from_camera_info,
)

H, W = 6, 8


def image_msg(arr: np.ndarray, encoding: str, stamp: float | None = None, big: bool = False):
    a = np.ascontiguousarray(arr.astype(arr.dtype.newbyteorder(">" if big else "<")))
    header = None
    if stamp is not None:  # ROS 2 style stamp
        header = SimpleNamespace(
            stamp=SimpleNamespace(sec=int(stamp), nanosec=int(stamp % 1 * 1e9))
        )
    return SimpleNamespace(
        encoding=encoding,
        height=a.shape[0],
        width=a.shape[1],
        step=a.strides[0],
        is_bigendian=int(big),
        data=a.tobytes(),
        header=header,
    )


def test_depth_encodings_in_mm_with_no_return_as_nan() -> None:
    mm = np.arange(H * W, dtype=np.uint16).reshape(H, W) + 300
    mm[0, 0] = 0
    for big in (False, True):
        d = depth_msg_to_mm(image_msg(mm, "16UC1", big=big))
        assert np.isnan(d[0, 0]) and d[1, 2] == mm[1, 2] and d.dtype == np.float32
    m = (mm / 1000.0).astype(np.float32)
    m[0, 1] = np.nan
    d = depth_msg_to_mm(image_msg(m, "32FC1"))
    assert np.isnan(d[0, 0]) and np.isnan(d[0, 1]) and abs(d[2, 3] - mm[2, 3]) < 1e-3
    with pytest.raises(CameraError, match="16UC1 or 32FC1"):
        depth_msg_to_mm(image_msg(mm, "8UC1"))


def test_ros_reader_pairs_colour_depth_and_info_by_stamp() -> None:
    # ROS time is the epoch (10.2 s now, say); the loop clock reads 500 s
    cam = RosRgbdCamera(
        "/c", "/d", "/i", timeout_s=0.05, time_fn=lambda: 500.0, wall_fn=lambda: 10.2
    )
    info = SimpleNamespace(k=[500.0, 0, 4.0, 0, 510.0, 3.0, 0, 0, 1], width=W, height=H)
    assert intrinsics_from_camera_info(SimpleNamespace(K=info.k, width=W, height=H)).fy == 510.0
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = 200
    cam.on_info(info)
    cam.on_rgb(image_msg(rgb, "rgb8", stamp=10.0))
    cam.on_depth(image_msg(np.full((H, W), 400, np.uint16), "16UC1", stamp=10.5))
    with pytest.raises(CameraError, match="no colour \\+ depth pair"):
        cam.read()  # stamps 0.5 s apart
    cam.on_depth(image_msg(np.full((H, W), 400, np.uint16), "16UC1", stamp=10.01))
    f = cam.read()
    # captured 0.2 s ago on the ROS clock: 0.2 s ago on the loop clock
    assert isinstance(f, RgbdFrame) and f.t == pytest.approx(499.8) and f.intrinsics.cx == 4.0
    assert f.rgb[0, 0, 0] == 200 and f.depth_mm[2, 2] == 400.0


def test_ros_reader_without_ros_says_what_to_install(monkeypatch) -> None:
    import deploy.vision.rgbd as rgbd

    real = rgbd.importlib.import_module

    def no_ros(name: str, *a, **k):
        if name.split(".")[0] in ("rclpy", "rospy"):
            raise ImportError(f"No module named {name!r}")
        return real(name, *a, **k)

    monkeypatch.setattr(rgbd.importlib, "import_module", no_ros)
    with pytest.raises(CameraError, match="install ROS 2"):
        RosRgbdCamera("/c", "/d", "/i").connect()


class FakeRealSense:
    """The pyrealsense2 calls RealSenseCamera makes, returning one fixed frame set."""

    stream = SimpleNamespace(depth="depth", color="color")
    format = SimpleNamespace(z16="z16", rgb8="rgb8")

    def __init__(self) -> None:
        self.enabled: list[tuple] = []
        self.stopped = False
        fake = self
        k = SimpleNamespace(fx=600.0, fy=601.0, ppx=4.0, ppy=3.0, width=W, height=H)
        vprof = SimpleNamespace(get_intrinsics=lambda: k)
        color = SimpleNamespace(
            get_data=lambda: np.full((H, W, 3), 90, np.uint8),
            get_timestamp=lambda: 12345.0,
            profile=SimpleNamespace(as_video_stream_profile=lambda: vprof),
        )
        z = np.full((H, W), 1000, np.uint16)
        z[1, 1] = 0
        depth = SimpleNamespace(get_data=lambda: z)
        frames = SimpleNamespace(get_color_frame=lambda: color, get_depth_frame=lambda: depth)
        sensor = SimpleNamespace(get_depth_scale=lambda: 0.00025)  # 0.25 mm per unit
        profile = SimpleNamespace(
            get_device=lambda: SimpleNamespace(first_depth_sensor=lambda: sensor)
        )

        class Config:
            def enable_stream(self, *a):
                fake.enabled.append(a)

        class Pipeline:
            def start(self, cfg):
                return profile

            def wait_for_frames(self):
                return "raw"

            def stop(self):
                fake.stopped = True

        self.config, self.pipeline = Config, Pipeline
        self.align = lambda to: SimpleNamespace(process=lambda raw: frames)


def test_realsense_reader_against_a_fake() -> None:
    fake = FakeRealSense()
    cam = RealSenseCamera(W, H, 15, module=fake)
    cam.connect()
    f = cam.read()
    assert ("depth", W, H, "z16", 15) in fake.enabled
    assert f.depth_mm[0, 0] == pytest.approx(250.0) and np.isnan(f.depth_mm[1, 1])
    # a stamp on the camera's own counter (no domain given: hardware_clock) is anchored to the
    # loop clock on arrival
    assert f.intrinsics.cx == 4.0 and f.rgb.shape == (H, W, 3)
    assert abs(f.t - time.monotonic()) < 1.0
    cam.disconnect()
    assert fake.stopped


def test_zivid_reader_against_a_fake() -> None:
    xyz = np.zeros((H, W, 3), np.float32)
    xyz[..., 2] = 700.0
    xyz[0, 0] = np.nan
    rgba = np.full((H, W, 4), 50, np.uint8)
    pc = SimpleNamespace(copy_data=lambda what: {"xyz": xyz, "rgba": rgba}[what])
    camera = SimpleNamespace(
        capture=lambda settings: SimpleNamespace(point_cloud=lambda: pc), disconnect=lambda: None
    )

    class Settings:
        Acquisition = object

        def __init__(self, acquisitions):
            self.acquisitions = acquisitions

    m = SimpleNamespace(fx=1800.0, fy=1801.0, cx=4.0, cy=3.0)
    zivid = SimpleNamespace(
        Application=lambda: SimpleNamespace(connect_camera=lambda: camera),
        Settings=Settings,
        experimental=SimpleNamespace(
            calibration=SimpleNamespace(intrinsics=lambda cam: SimpleNamespace(camera_matrix=m))
        ),
    )
    cam = ZividCamera(module=zivid)
    cam.connect()
    f = cam.read()
    assert np.isnan(f.depth_mm[0, 0]) and f.depth_mm[1, 1] == 700.0 and f.xyz_mm is not None
    assert f.intrinsics.fx == 1800.0 and f.rgb[0, 0, 0] == 50


def test_height_image_from_depth_and_camera_pose() -> None:
    k = (500.0, 500.0, W / 2, H / 2)
    from deploy.vision.rgbd import Intrinsics

    # camera 400 mm above the board looking straight down (camera z = -board z)
    r = np.diag([1.0, -1.0, -1.0])
    t = np.array([0.0, 0.0, 400.0])
    vs, us = np.mgrid[0:H, 0:W]
    depth = np.full((H, W), 400.0, np.float32)
    depth[2, 3] = 385.0  # something 15 mm tall
    f = RgbdFrame(np.zeros((H, W, 3), np.uint8), depth, Intrinsics(*k, W, H), 0.0, 1)
    h = height_image(f, (r, t))
    assert abs(h[0, 0]) < 1e-4 and abs(h[2, 3] - 15.0) < 1e-4
    assert np.allclose(project(np.array([[0.0, 0.0, 400.0]]), k), [[W / 2, H / 2]])
