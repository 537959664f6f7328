"""The dVRK adapter against the in-package fake crtk/dvrk API, both return conventions."""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deploy.core.clock import FakeClock
from deploy.core.interfaces import Pose, Robot
from deploy.policy.onnx_policy import vote
from deploy.policy.servo import ServoConfig, run_correction
from deploy.robot.dvrk import DvrkRobot
from deploy.robot.dvrk_connection import (
    DvrkConfig,
    DvrkError,
    DvrkUnavailableError,
    PsmMapping,
    import_dvrk_modules,
)
from deploy.robot.fake_dvrk import FakeDvrk, Frame, Rotation, Vector

CONVENTIONS = ["tuple", "bare"]
CFG = DvrkConfig(origin_m=(-0.05, 0.02), z_travel_m=-0.10, z_grasp_m=-0.115)


def start_frame(cfg: DvrkConfig = CFG, x=50.0, y=30.0, roll=0.0) -> Frame:
    """The PSM frame of a robot-frame pose at travel height (built with the fake PyKDL)."""
    import deploy.robot.fake_dvrk as kdl

    return PsmMapping(cfg, kdl).to_psm(x, y, roll, cfg.z_travel_m)


def make(convention: str = "tuple", cfg: DvrkConfig = CFG, **fake_kw):
    clock = FakeClock(10.0)
    fake = FakeDvrk(
        convention,
        initial_frame=start_frame(cfg),
        time_fn=clock.now,
        sleep_fn=clock.advance,
        **fake_kw,
    )
    robot = DvrkRobot(cfg, modules=fake, threaded=False, time_fn=clock.now)
    return clock, fake, robot


# --- connection and reading -----------------------------------------------------------------


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_connect_and_read_both_conventions(convention: str) -> None:
    clock, fake, robot = make(convention)
    robot.connect()
    assert isinstance(robot, Robot)
    psm = fake.psm
    assert psm.enabled and psm.homed and fake.rals[0].spinning
    assert [e[0] for e in psm.log][:2] == ["enable", "home"]
    pose = robot.commanded_pose()
    assert pose.x == pytest.approx(50.0) and pose.y == pytest.approx(30.0)
    assert pose.roll == pytest.approx(0.0, abs=1e-9)
    assert not robot.is_down() and not robot.is_busy()
    psm.measured_offset_m = np.array([0.002, -0.001, 0.0])  # encoders disagree by (2, -1) mm
    enc = robot.encoder_pose()
    assert (enc.x, enc.y) == (pytest.approx(52.0), pytest.approx(29.0))
    q = robot.joint_positions()
    assert q.shape == (6,) and np.isfinite(q).all()
    robot.disconnect()
    assert not fake.rals[0].is_shutdown and fake.rclpy_ok  # ROS is left to the process
    robot.disconnect()  # idempotent


def test_missing_modules_say_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("crtk", "dvrk", "PyKDL"):
        monkeypatch.setitem(sys.modules, name, None)  # makes `import name` raise ImportError
    with pytest.raises(DvrkUnavailableError) as e:
        import_dvrk_modules()
    msg = str(e.value)
    assert "crtk, dvrk, PyKDL" in msg and "crtk_python_client" in msg and "dvrk_python" in msg
    assert isinstance(e.value, ImportError)
    with pytest.raises(DvrkUnavailableError):
        DvrkRobot(CFG).connect()


def test_connection_failures_raise_clearly() -> None:
    _, _, robot = make(connected=False)
    with pytest.raises(DvrkError, match="no connection to the dVRK console"):
        robot.connect()
    _, _, robot = make(can_enable=False)
    with pytest.raises(DvrkError, match="could not enable"):
        robot.connect()
    _, _, robot = make(can_home=False)
    with pytest.raises(DvrkError, match="could not home"):
        robot.connect()
    _, _, robot = make()
    with pytest.raises(RuntimeError, match="not connected"):
        robot.move_to(Pose(1, 2, 0))


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="orthonormal"):
        DvrkConfig(axes=((2.0, 0.0), (0.0, 1.0)))
    with pytest.raises(ValueError, match="low < high"):
        DvrkConfig(x_limits_mm=(5.0, 5.0))


# --- motion -----------------------------------------------------------------------------------


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_small_step_is_interpolated_with_servo_cp(convention: str) -> None:
    clock, fake, robot = make(convention)
    robot.connect()
    applied = robot.move_to(Pose(51.0, 30.0, 0.0), speed=10.0)  # 1 mm at 10 mm/s: 0.1 s
    assert applied == Pose(51.0, 30.0, 0.0)
    assert robot.is_busy() and fake.psm.commands("move_cp") == []
    n = 0
    while robot.servo_step(clock.now()):
        clock.advance(1 / CFG.servo_hz)
        n += 1
        if n == 10:  # the 10th setpoint, sent at t0 + 9 / 200 s, is 0.45 mm along
            assert robot.commanded_pose().x == pytest.approx(50.45, abs=1e-6)
    assert n == 20 and not robot.is_busy()
    assert robot.commanded_pose().x == pytest.approx(51.0)
    # every servo_cp is reachable: at most speed / rate = 0.05 mm from the last
    assert fake.psm.servo_jumps == 0
    assert fake.psm.max_servo_jump_m <= 0.05e-3 + 1e-9
    z = [e[2].p[2] for e in fake.psm.commands("servo_cp")]
    assert np.allclose(z, CFG.z_travel_m)  # fixed height


def run(clock: FakeClock, robot: DvrkRobot, seconds: float | None = None) -> int:
    """Step the interpolator at its rate until it is done (or for ``seconds``)."""
    n, end = 0, None if seconds is None else clock.now() + seconds
    while robot.servo_step(clock.now()):
        clock.advance(1 / CFG.servo_hz)
        n += 1
        if end is not None and clock.now() >= end:
            break
    return n


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_long_move_is_a_straight_servo_line_without_waiting(convention: str) -> None:
    clock, fake, robot = make(convention)
    robot.connect()
    robot.move_to(Pose(80.0, 40.0, 0.5), speed=20.0)
    assert robot.is_busy()  # returned at once; the arm is still moving
    run(clock, robot, 0.5)
    mid = robot.commanded_pose()
    assert 50.0 < mid.x < 80.0
    run(clock, robot)
    assert not robot.is_busy() and fake.psm.commands("move_cp") == []
    end = robot.commanded_pose()
    assert (end.x, end.y, end.roll) == (
        pytest.approx(80.0),
        pytest.approx(40.0),
        pytest.approx(0.5),
    )
    # every setpoint on the line at the travel height, each a small step from the last
    sent = np.array([[*e[2].p._v] for e in fake.psm.commands("servo_cp")])
    assert np.allclose(sent[:, 2], CFG.z_travel_m) and fake.psm.servo_jumps == 0


def test_hold_stops_a_running_move() -> None:
    clock, fake, robot = make()
    robot.connect()
    robot.move_to(Pose(90.0, 30.0, 0.0), speed=20.0)
    run(clock, robot, 0.5)  # 10 mm of 40 at 20 mm/s
    robot.hold()
    held = robot.commanded_pose()
    assert not robot.is_busy() and not robot.servo_step(clock.now())
    clock.advance(2.0)
    assert robot.commanded_pose() == held and held.x == pytest.approx(60.0, abs=0.2)


def test_workspace_and_move_length_clipped_at_the_actuator() -> None:
    cfg = DvrkConfig(origin_m=CFG.origin_m, max_move_mm=20.0)
    clock, fake, robot = make(cfg=cfg)
    robot.connect()
    applied = robot.move_to(Pose(500.0, 30.0, 0.0))
    assert applied.x == pytest.approx(70.0)  # 20 mm toward the (clipped) x limit
    assert robot.clips["workspace"] == 1 and robot.clips["move_length"] == 1
    applied = robot.move_to(Pose(50.0, -99.0, 9.0))  # y clipped to -10, then 20 mm from y = 30
    assert applied.y == pytest.approx(10.0) and applied.roll == pytest.approx(math.pi)
    n = len(fake.psm.log)
    with pytest.raises(ValueError, match="non-finite"):  # a DvrkError that is a ValueError
        robot.move_to(Pose(float("nan"), 1.0, 0.0))
    (held,) = fake.psm.log[n:]  # nothing sent but a hold where the setpoint is
    assert held[0] == "servo_cp" and math.isfinite(held[2].p[0])


def test_interpolation_speed_is_capped() -> None:
    clock, fake, robot = make()
    robot.connect()
    robot.move_to(Pose(52.0, 30.0, 0.0), speed=1e6)
    assert robot.clips["speed"] == 1
    steps = 0
    while robot.servo_step(clock.now()):
        clock.advance(1 / CFG.servo_hz)
        steps += 1
    assert steps == pytest.approx(2.0 / CFG.max_speed_mm_s * CFG.servo_hz, abs=1)


def test_heights_and_jaws() -> None:
    clock, fake, robot = make()
    robot.connect()
    robot.set_height(True)
    assert robot.is_down() and robot.is_busy()
    run(clock, robot)
    z = [e[2].p[2] for e in fake.psm.commands("servo_cp")]
    assert z[-1] == pytest.approx(CFG.z_grasp_m) and np.all(np.diff(z) <= 1e-12)  # straight down
    robot.move_to(Pose(50.5, 30.0, 0.0))
    run(clock, robot)
    assert fake.psm.commands("servo_cp")[-1][2].p[2] == pytest.approx(CFG.z_grasp_m)
    robot.set_jaw(True)
    assert robot.jaw_open() and robot.is_busy()
    (op,) = fake.psm.commands("jaw.open")
    assert op[2] == pytest.approx(math.radians(65.0))
    clock.advance(1.0)
    assert not robot.is_busy()
    robot.set_jaw(False)
    assert not robot.jaw_open() and fake.psm.commands("jaw.close")
    run(clock, robot)
    robot.set_height(False)
    assert not robot.is_down()
    assert fake.psm.commands("move_cp") == []


def test_threaded_interpolator_in_real_time() -> None:
    fake = FakeDvrk("bare", initial_frame=start_frame())
    robot = DvrkRobot(CFG, modules=fake)
    robot.connect()
    try:
        robot.move_to(Pose(50.0, 31.0, 0.0), speed=20.0)  # 0.05 s
        deadline = time.monotonic() + 2.0
        while robot.is_busy() and time.monotonic() < deadline:
            time.sleep(0.005)
        assert not robot.is_busy()
        assert robot.commanded_pose().y == pytest.approx(31.0)
        assert 3 <= len(fake.psm.commands("servo_cp")) <= 40
        assert fake.psm.servo_jumps == 0
    finally:
        robot.disconnect()


# --- frame mapping ----------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    x=st.floats(-20, 120),
    y=st.floats(-20, 80),
    roll=st.floats(-3.1, 3.1),
    angle=st.floats(-math.pi, math.pi),
    mirror=st.booleans(),
    ox=st.floats(-0.1, 0.1),
    oy=st.floats(-0.1, 0.1),
    tool_yaw=st.floats(-1.0, 1.0),
    roll_offset=st.floats(-0.5, 0.5),
)
def test_mapping_round_trip(x, y, roll, angle, mirror, ox, oy, tool_yaw, roll_offset) -> None:
    import deploy.robot.fake_dvrk as kdl

    c, s = math.cos(angle), math.sin(angle)
    axes = ((c, -s), (s, c)) if not mirror else ((c, s), (s, -c))
    cfg = DvrkConfig(
        origin_m=(ox, oy),
        axes=axes,
        tool_rpy0=(math.pi, 0.0, tool_yaw),
        roll_offset_rad=roll_offset,
    )
    m = PsmMapping(cfg, kdl)
    frame = m.to_psm(x, y, roll, -0.1)
    pose, z = m.from_psm(frame)
    assert pose.x == pytest.approx(x, abs=1e-6) and pose.y == pytest.approx(y, abs=1e-6)
    assert z == pytest.approx(-0.1)
    d = (pose.roll - roll + math.pi) % (2 * math.pi) - math.pi
    assert abs(d) < 1e-6


def test_mapping_units_and_axes() -> None:
    import deploy.robot.fake_dvrk as kdl

    cfg = DvrkConfig(origin_m=(0.1, 0.2), axes=((0.0, -1.0), (1.0, 0.0)))
    f = PsmMapping(cfg, kdl).to_psm(10.0, 0.0, 0.0, -0.1)  # robot +x is PSM +y
    assert (f.p[0], f.p[1], f.p[2]) == (pytest.approx(0.1), pytest.approx(0.21), -0.1)


def test_fake_kdl_matches_pykdl_conventions() -> None:
    r = Rotation.RPY(0.1, -0.2, 0.3)
    assert r.GetRPY() == pytest.approx((0.1, -0.2, 0.3))
    f = Frame(Rotation.RotZ(math.pi / 2), Vector(1, 0, 0))
    v = f * Vector(1, 0, 0)
    assert (v.x(), v.y(), v.z()) == (pytest.approx(1.0), pytest.approx(1.0), 0.0)
    g = f * f.Inverse()
    assert g.p.Norm() == pytest.approx(0.0, abs=1e-12)


# --- the correction loop on the adapter --------------------------------------------------


class StepClock(FakeClock):
    """A fake clock whose sleep steps the adapter's interpolator at its servo rate."""

    def __init__(self, t0: float = 0.0) -> None:
        super().__init__(t0)
        self.robot: DvrkRobot | None = None

    def sleep_until(self, t: float) -> None:
        while self.now() < t - 1e-12:
            self.advance(min(1 / CFG.servo_hz, t - self.now()))
            if self.robot is not None:
                self.robot.servo_step(self.now())


class SeqCamera:
    """A camera whose frames change every read (so none looks stale), stamped on ``clock``,
    with the identity as its world-to-pixel map."""

    def __init__(self, clock: FakeClock) -> None:
        self.clock, self.seq = clock, 0

    def read(self):
        from deploy.core.interfaces import Frame as CamFrame

        self.seq += 1
        rgb = np.full((8, 8, 3), self.seq % 256, np.uint8)
        return CamFrame(rgb, self.clock.now(), self.seq)

    def world_to_pixel(self, xy):
        return xy


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_correction_loop_drives_the_adapter(convention: str) -> None:

    clock = StepClock(5.0)
    fake = FakeDvrk(
        convention, initial_frame=start_frame(), time_fn=clock.now, sleep_fn=clock.advance
    )
    robot = DvrkRobot(CFG, modules=fake, threaded=False, time_fn=clock.now)
    clock.robot = robot
    robot.connect()
    goal = np.array([52.0, 31.0])

    class Pol:
        def query(self, crop, subtask):
            d = goal - robot.commanded_pose().xy()
            n = float(np.linalg.norm(d))
            p = 0.9 if n < 0.3 else 0.1
            return vote(np.tile(d / max(n, 1e-9), (4, 1)), np.full(4, p), 0.7, 3)

    res = run_correction(
        robot,
        SeqCamera(clock),
        Pol(),
        lambda rgb, c: rgb,
        (0, 0),
        "pick",
        clock=clock,
        cfg=ServoConfig(step_mm=0.5),
    )
    assert res.outcome == "terminated"
    assert np.linalg.norm(robot.commanded_pose().xy() - goal) < 0.3
    assert fake.psm.servo_jumps == 0 and fake.psm.commands("move_cp") == []
    robot.disconnect()


# --- config files and CLI ---------------------------------------------------------------------


def test_load_dvrk_config(tmp_path) -> None:
    from deploy.robot.dvrk_connection import load_dvrk_config

    p = tmp_path / "psm.toml"
    p.write_text(
        'arm = "PSM2"\norigin_m = [0.01, -0.02]\naxes = [[0.0, -1.0], [1.0, 0.0]]\n'
        "z_grasp_m = -0.12\n"
    )
    cfg = load_dvrk_config(p)
    assert cfg.arm == "PSM2" and cfg.origin_m == (0.01, -0.02) and cfg.axes[0] == (0.0, -1.0)
    p.write_text("arm = 'PSM1'\nspeed = 3\n")
    with pytest.raises(ValueError, match=r"psm.toml: unknown field\(s\) \['speed'\]"):
        load_dvrk_config(p)
    p.write_text("axes = [[2.0, 0.0], [0.0, 1.0]]\n")
    with pytest.raises(ValueError, match="psm.toml: DvrkConfig.axes must be an orthonormal"):
        load_dvrk_config(p)


def test_hardware_config_from_args_uses_the_one_camera_spec(tmp_path) -> None:
    import argparse

    from deploy.rig.hardware import (
        HardwareConfig,
        add_hardware_args,
        build_hardware,
        hardware_config_from_args,
    )
    from deploy.vision.camera import OpenCVCamera, PlaybackCamera, RosImageCamera

    parser = add_hardware_args(argparse.ArgumentParser())
    robot, cam = build_hardware(hardware_config_from_args(parser.parse_args(["--arm", "PSM3"])))
    assert robot.cfg.arm == "PSM3" and isinstance(cam, OpenCVCamera) and cam.source == 0
    args = parser.parse_args(["--camera", "ros:/zivid/color/image_color"])
    assert isinstance(build_hardware(hardware_config_from_args(args))[1], RosImageCamera)
    assert isinstance(build_hardware(HardwareConfig(camera="fake"))[1], PlaybackCamera)
    with pytest.raises(ValueError, match="ros needs a source"):
        build_hardware(HardwareConfig(camera="ros"))
    with pytest.raises(ValueError, match="kind must be one of"):
        build_hardware(HardwareConfig(camera="usb:0"))
