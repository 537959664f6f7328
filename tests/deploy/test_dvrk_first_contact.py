"""The adapter against the fake dVRK behaving as crtk 1.2-1.4, dvrk_python 2.2-2.4 and the
console do on a first session: expired move handles, ROS shutdown and start-up order, getters
before data and zero stamps, commands while the arm is not ready, joint-space ``move_cp``, the
cannula, a servo_cp freezing a moving jaw, readbacks that lag.
"""

from __future__ import annotations

import math
import sys
from types import SimpleNamespace

import numpy as np
import pytest

import deploy.robot.fake_dvrk as kdl
from deploy.core.clock import FakeClock
from deploy.core.interfaces import Pose
from deploy.robot.dvrk import CANNULA_INSERTION_M, DvrkRobot
from deploy.robot.dvrk_connection import DvrkConfig, DvrkError, PsmMapping
from deploy.robot.fake_dvrk import FakeDvrk, FakeROSException, rcm_fk, rcm_ik

CFG = DvrkConfig(origin_m=(-0.05, 0.02), z_travel_m=-0.10, z_grasp_m=-0.115)


def make(cfg: DvrkConfig = CFG, x: float = 50.0, y: float = 30.0, z: float | None = None, **kw):
    clock = FakeClock(10.0)
    start = PsmMapping(cfg, kdl).to_psm(x, y, 0.0, cfg.z_travel_m if z is None else z)
    fake = FakeDvrk(initial_frame=start, time_fn=clock.now, sleep_fn=clock.advance, **kw)
    robot = DvrkRobot(cfg, modules=fake, threaded=False, time_fn=clock.now)
    return clock, fake, robot


def run(clock: FakeClock, robot: DvrkRobot, record=None) -> None:
    while robot.servo_step(clock.now()):
        clock.advance(1 / CFG.servo_hz)
        if record is not None:
            record()


# --- move handles -------------------------------------------------------------------------------
def test_move_handles_are_not_polled_after_crtk_s_30_s_timeout() -> None:
    clock, fake, robot = make()
    robot.connect()
    robot.set_jaw(True)
    handle = robot._jaw_handle
    clock.advance(31.0)
    with pytest.raises(RuntimeWarning, match="after timeout"):  # what crtk's handle does
        handle.is_busy()
    # /status, a place sent long after its pick, a long trial: none of them raise
    assert not robot.is_busy()
    robot.move_to(Pose(60.0, 30.0, 0.0))
    run(clock, robot)
    clock.advance(45.0)
    assert not robot.is_busy()
    robot.set_jaw(False)
    clock.advance(0.01)
    assert robot.is_busy()  # a fresh jaw command is polled again
    clock.advance(40.0)
    assert not robot.is_busy()


def test_a_jaw_handle_polled_once_done_is_dropped() -> None:
    clock, fake, robot = make()
    robot.connect()
    robot.set_jaw(True)
    clock.advance(1.0)
    assert not robot.is_busy() and robot._jaw_handle is None


# --- ROS: shutdown, start-up order -------------------------------------------------------------
@pytest.mark.parametrize("ros", [1, 2])
def test_disconnect_leaves_ros_to_the_process(ros: int) -> None:
    clock, fake, robot = make(ros_version=ros)
    robot.connect()
    robot.disconnect()  # crtk 1.4's ral.shutdown() raises on ROS 1: it is not called
    assert fake.rclpy_ok  # on ROS 2 it would have stopped every node, the camera's too
    if ros == 1:  # what the fake's ral does when called, as crtk 1.4's
        with pytest.raises(RuntimeError, match="shutdown"):
            fake.rals[0].shutdown()
    else:
        fake.rals[0].shutdown()
        assert not fake.rclpy_ok


def test_ros1_camera_first_then_arm_and_arm_first_then_camera(monkeypatch) -> None:
    from deploy.vision.camera import ros_subscribe

    # the camera subscribes first (the recorder opens it before the arm): it inits the node
    clock, fake, robot = make(ros_version=1)
    subs: list = []
    rospy = fake.rospy
    rospy.Subscriber = lambda *a, **k: subs.append(a) or SimpleNamespace(unregister=lambda: None)
    msgs = SimpleNamespace(Image=object, CameraInfo=object)
    monkeypatch.setitem(sys.modules, "rospy", rospy)
    monkeypatch.setitem(sys.modules, "sensor_msgs", SimpleNamespace(msg=msgs))
    monkeypatch.setitem(sys.modules, "sensor_msgs.msg", msgs)
    ros_subscribe("ros1", "ivs_camera", [("/image", "Image", print, 1)], "camera")
    assert rospy.node == "ivs_camera"
    robot.connect()  # crtk's ral joins the node instead of calling init_node again
    assert robot.commanded_pose().x == pytest.approx(50.0)
    # the other order: the arm first, then the camera (which sees the node and joins it)
    clock, fake, robot = make(ros_version=1)
    monkeypatch.setitem(sys.modules, "rospy", fake.rospy)
    fake.rospy.Subscriber = rospy.Subscriber
    robot.connect()
    ros_subscribe("ros1", "ivs_camera", [("/image", "Image", print, 1)], "camera")
    assert fake.rospy.node == "ivs_deploy" and len(subs) == 2
    with pytest.raises(FakeROSException):  # what a second init_node does
        fake.rospy.init_node("again")


# --- getters before data, zero stamps ----------------------------------------------------------
@pytest.mark.parametrize("convention", ["tuple", "bare"])
def test_connect_waits_for_the_first_messages(convention: str) -> None:
    clock, fake, robot = make(convention=convention, first_data_s=0.3)
    psm_getter_error = TimeoutError if convention == "tuple" else RuntimeWarning
    robot.connect()
    assert clock.now() >= 10.3 and robot.commanded_pose().x == pytest.approx(50.0)
    # a psm that never publishes: a clear error naming the topic, within timeout_s
    cfg = DvrkConfig(origin_m=CFG.origin_m, timeout_s=0.5)
    clock, fake, robot = make(cfg, convention=convention, first_data_s=1e9)
    with pytest.raises(DvrkError, match="no setpoint_cp from the console within 0.5 s"):
        robot.connect()
    with pytest.raises(psm_getter_error):
        fake.psm.setpoint_cp()


def test_the_recorder_reads_only_after_the_first_messages() -> None:
    from collect.dvrk_backend import DvrkBackend, DvrkRecorderConfig
    from deploy.vision.camera import CameraConfig, PlaybackCamera

    clock = FakeClock(5.0)
    start = PsmMapping(CFG, kdl).to_psm(40.0, 20.0, 0.0, CFG.z_travel_m)
    fake = FakeDvrk(
        initial_frame=start, time_fn=clock.now, sleep_fn=clock.advance, first_data_s=0.2
    )
    frames = np.zeros((2, 48, 64, 3), np.uint8)
    cam = PlaybackCamera(frames, CameraConfig(), clock=clock, loop=True)
    dcfg = DvrkConfig(origin_m=CFG.origin_m, home_on_connect=False)
    backend = DvrkBackend(DvrkRecorderConfig(dvrk=dcfg), cam, modules=fake, clock=clock)
    backend.connect()  # reads measured_cp right after connecting: no TimeoutError
    assert clock.now() >= 5.2


def test_zero_stamps_are_invalid_data() -> None:
    cfg = DvrkConfig(origin_m=CFG.origin_m, timeout_s=0.3, home_on_connect=False)
    clock, fake, robot = make(cfg)  # never homed: dVRK 2.4 stamps its data 0
    with pytest.raises(DvrkError, match="stamped 0"):
        robot.connect()
    clock, fake, robot = make()
    robot.connect()
    fake.psm.homed = False  # unhomed under us: the readback is invalid from then on
    with pytest.raises(DvrkError, match="stamped 0"):
        robot.commanded_pose()


# --- commands while not ready --------------------------------------------------------------------
def test_commands_while_not_enabled_are_refused_not_dropped() -> None:
    clock, fake, robot = make()
    robot.connect()
    fake.psm.power_off()  # an e-stop: the console would drop every command, silently
    n = len(fake.psm.log)
    for command in (
        lambda: robot.move_to(Pose(55.0, 30.0, 0.0)),
        lambda: robot.set_height(True),
        lambda: robot.set_jaw(True),
    ):
        with pytest.raises(DvrkError, match="not enabled"):
            command()
    assert fake.psm.log[n:] == [] and not robot.is_busy()  # nothing sent, nothing waited on
    # a power fault during a move stops the interpolation with the reason
    clock, fake, robot = make()
    robot.connect()
    robot.move_to(Pose(60.0, 30.0, 0.0))
    robot.servo_step(clock.now())
    fake.psm.power_off()
    clock.advance(0.005)
    with pytest.raises(DvrkError, match="not enabled"):
        robot.servo_step(clock.now())
    assert not fake.psm.commands("dropped")
    with pytest.raises(DvrkError):
        robot.move_to(Pose(61.0, 30.0, 0.0))


# --- move_cp plans in joint space ----------------------------------------------------------------
def test_the_fake_move_cp_sags_as_the_console_s_joint_space_trajectory() -> None:
    clock, fake, robot = make()
    robot.connect()
    psm = fake.psm
    a = PsmMapping(CFG, kdl).to_psm(0.0, 30.0, 0.0, CFG.z_travel_m)
    b = PsmMapping(CFG, kdl).to_psm(100.0, 30.0, 0.0, CFG.z_travel_m)
    psm.servo_cp(a)
    psm.move_cp(b)
    z = []
    while psm.is_busy():
        clock.advance(0.02)
        z.append(psm.setpoint_cp()[0].p[2])
    sag_mm = 1e3 * (CFG.z_travel_m - min(z))
    assert 8.0 < sag_mm < 16.0  # about 12 mm below the line over 100 mm
    q = rcm_ik(np.array([0.03, -0.02, -0.1]))
    assert np.allclose(rcm_fk(q), [0.03, -0.02, -0.1])


def test_long_travel_moves_stay_on_the_straight_line() -> None:
    clock, fake, robot = make(x=0.0)
    robot.connect()
    z: list[float] = []
    robot.move_to(Pose(100.0, 30.0, 0.0), speed=30.0)
    run(clock, robot, lambda: z.append(fake.psm._current()[0].p[2]))
    assert robot.commanded_pose().x == pytest.approx(100.0)
    assert max(abs(1e3 * (np.array(z) - CFG.z_travel_m))) < 0.01  # no sag into the blocks


# --- the cannula -----------------------------------------------------------------------------------
def test_a_tool_short_of_the_cannula_is_refused_at_connect() -> None:
    cfg = DvrkConfig(origin_m=(-0.05, 0.02), z_travel_m=-0.030, z_grasp_m=-0.040)
    clock, fake, robot = make(cfg, x=50.0, y=-20.0)  # 30 mm below the RCM, near its axis
    tip_to_rcm = float(np.linalg.norm(fake.initial_frame.p._v))
    assert tip_to_rcm + fake.tip_offset_m < CANNULA_INSERTION_M
    with pytest.raises(DvrkError, match="short of the cannula"):
        robot.connect()
    # what the console does with a Cartesian command then: drops it (the GUI says why)
    handle = fake.psm.move_cp(fake.initial_frame)
    assert fake.psm.commands("dropped")[-1][3] == "tool not inserted past the cannula"
    assert handle.is_busy()  # and the handle reports busy until it expires
    clock.advance(31.0)
    with pytest.raises(RuntimeWarning):
        handle.is_busy()


# --- a servo_cp freezes a moving jaw ------------------------------------------------------------------
def test_a_move_waits_for_the_jaw_before_its_first_servo_cp() -> None:
    clock, fake, robot = make()
    robot.connect()
    robot.set_jaw(True)  # 65 deg at 4 rad/s: about 0.28 s
    robot.move_to(Pose(52.0, 30.0, 0.0))
    run(clock, robot)
    angle = float(fake.psm.jaw.measured_js()[0][0])
    assert angle == pytest.approx(CFG.jaw_open_rad) and fake.psm.frozen_jaw_moves == 0
    assert robot.commanded_pose().x == pytest.approx(52.0)
    # the fake's servo_cp does freeze a moving jaw (what the adapter waits for)
    robot.set_jaw(False)
    clock.advance(0.05)
    fake.psm.servo_cp(fake.psm.setpoint_cp()[0])
    assert fake.psm.frozen_jaw_moves == 1


# --- readbacks that lag, a long session ---------------------------------------------------------------
def test_a_realistic_fake_runs_corrections_for_more_than_a_minute() -> None:
    clock = FakeClock(0.0)
    start = PsmMapping(CFG, kdl).to_psm(50.0, 30.0, 0.0, CFG.z_travel_m)
    fake = FakeDvrk.realistic(initial_frame=start, time_fn=clock.now, sleep_fn=clock.advance)
    robot = DvrkRobot(CFG, modules=fake, threaded=False, time_fn=clock.now)
    robot.connect()
    rng = np.random.default_rng(0)
    robot.set_jaw(True)
    while clock.now() < 75.0:  # handles older than 30 s, readbacks 5 ms behind
        p = robot.commanded_pose()
        step = rng.normal(0.0, 0.6, 2)
        robot.move_to(Pose(p.x + step[0], p.y + step[1], 0.0))
        run(clock, robot)
        clock.advance(0.1)
        assert not robot.is_busy()
    assert sum(robot.refusals.values()) == 0 and fake.psm.servo_jumps == 0
    robot.set_height(True)
    run(clock, robot)
    assert robot.is_down() and math.isfinite(robot.encoder_pose().x)
