"""Camera<->robot registration: the fits, the ball, the grid visit on the sim and over FakeDvrk."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from deploy.core.clock import FakeClock
from deploy.rig.register import BallDetector, RegistrationConfig, Rig, fit_samples, register
from deploy.robot.dvrk import DvrkRobot
from deploy.robot.dvrk_connection import DvrkConfig, PsmMapping
from deploy.robot.fake_dvrk import FakeDvrk
from deploy.vision.registration import RegistrationError, load_registration
from deploy.vision.registration_fit import (
    DegenerateFit,
    apply_affine,
    backproject,
    fit_affine_2d,
    fit_rigid_3d,
    project,
)

A_TRUE = np.array([[7.6, 0.4, 20.0], [0.35, -7.55, 500.0]])


def rot(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


# --- fits ---------------------------------------------------------------------------------------
def test_affine_fit_recovers_map_and_reports_noise() -> None:
    r = np.random.default_rng(0)
    src = r.uniform(0, 100, (40, 2))
    dst = apply_affine(A_TRUE, src) + r.normal(0, 0.3, (40, 2))
    fit = fit_affine_2d(src, dst)
    assert np.allclose(fit.matrix[:, :2], A_TRUE[:, :2], atol=0.01)
    assert np.allclose(fit.matrix[:, 2], A_TRUE[:, 2], atol=0.5)
    assert 0.2 < fit.rms < 0.5 and fit.n == 40


def test_affine_fit_refuses_degenerate_sets() -> None:
    line = np.column_stack([np.linspace(0, 90, 12), np.linspace(0, 45, 12)])
    with pytest.raises(DegenerateFit, match="collinear"):
        fit_affine_2d(line, apply_affine(A_TRUE, line))
    with pytest.raises(DegenerateFit, match="at least"):
        fit_affine_2d(line[:3] + [[0, 0], [0, 5], [3, 0]], line[:3], min_points=4)


def test_rigid_fit_with_noise_planar_and_scaled() -> None:
    r = np.random.default_rng(1)
    rr, t = rot([0.3, -1.0, 0.4], 2.1), np.array([120.0, -40.0, 300.0])
    src = r.uniform(-50, 50, (30, 3))
    dst = src @ rr.T + t + r.normal(0, 0.2, (30, 3))
    fit = fit_rigid_3d(src, dst)
    assert np.allclose(fit.rotation, rr, atol=0.01) and np.allclose(fit.translation, t, atol=0.3)
    assert 0.1 < fit.rms < 0.5 and np.isclose(np.linalg.det(fit.rotation), 1.0)
    planar = src.copy()
    planar[:, 2] = 0.0  # one height: a plane is enough, a line is not
    fit = fit_rigid_3d(planar, planar @ rr.T + t)
    assert np.allclose(fit.rotation, rr, atol=1e-9)
    fit = fit_rigid_3d(src, 1.7 * src @ rr.T + t, with_scale=True)
    assert math.isclose(fit.scale, 1.7, rel_tol=1e-9) and np.allclose(fit.rotation, rr)
    with pytest.raises(DegenerateFit, match="collinear"):
        line = np.outer(np.arange(10.0), [1.0, 2.0, 0.5])
        fit_rigid_3d(line, line + 1.0)


def test_rigid_fit_never_returns_a_reflection() -> None:
    r = np.random.default_rng(2)
    src = r.uniform(-50, 50, (20, 3))
    mirrored = src * [1.0, 1.0, -1.0]  # the best orthogonal map is a mirror
    fit = fit_rigid_3d(src, mirrored)
    assert np.isclose(np.linalg.det(fit.rotation), 1.0)
    assert fit.rms > 1.0  # a rotation cannot explain a mirror: the residual says so
    # the mirror of a planar set is a rotation by 180 deg about an in-plane axis: exact
    planar = src * [1.0, 1.0, 0.0]
    fit = fit_rigid_3d(planar, planar * [1.0, -1.0, 1.0])
    assert np.isclose(np.linalg.det(fit.rotation), 1.0) and fit.rms < 1e-9


def test_backproject_and_project_round_trip() -> None:
    k = (600.0, 605.0, 320.0, 240.0)
    p = np.array([[10.0, -20.0, 400.0], [-30.0, 5.0, 350.0]])
    uv = project(p, k)
    assert np.allclose(backproject(uv, p[:, 2], k), p)


# --- the ball -----------------------------------------------------------------------------------
def ball_image(uv: tuple[float, float], r_px: float = 12.0, shape=(480, 640)) -> np.ndarray:
    img = np.full((*shape, 3), (160, 40, 36), np.uint8)
    s = 16
    c = (int(round(uv[0] * s)), int(round(uv[1] * s)))
    cv2.circle(img, c, int(r_px * s), (40, 90, 225), -1, cv2.LINE_AA, 4)
    return img


def test_ball_detector_is_subpixel_and_says_none() -> None:
    det = BallDetector()
    for uv in [(100.3, 200.7), (411.55, 77.25)]:
        got = det.find(ball_image(uv))
        assert got is not None and math.dist(got, uv) < 0.1
    assert det.find(np.full((100, 100, 3), (160, 40, 36), np.uint8)) is None


# --- refusals -----------------------------------------------------------------------------------
def test_config_and_fit_refusals() -> None:
    with pytest.raises(ValueError, match="min_points"):
        RegistrationConfig(nx=3, ny=3)
    with pytest.raises(ValueError, match="leaves"):
        RegistrationConfig(x_mm=(-7.0, 80.0))
    with pytest.raises(ValueError, match="speed_mm_s"):
        RegistrationConfig(speed_mm_s=100.0)
    cfg = RegistrationConfig(nx=4, ny=3, approaches=2)
    enc = np.zeros((12, 2, 2))
    enc[:, :, 0] = np.linspace(0, 90, 12)[:, None]
    enc[:, :, 1] = 5.0  # every point on one line
    data = {"encoder": enc, "pixel": apply_affine(A_TRUE, enc), "xyz": np.full((12, 2, 3), np.nan)}
    with pytest.raises(RegistrationError, match="collinear"):
        fit_samples(data, cfg)
    enc[:, :, 1] = np.arange(12)[:, None] * 4.0 % 40
    px = apply_affine(A_TRUE, enc)
    px[3] += 40.0  # one point far off: the ball was mistaken
    with pytest.raises(RegistrationError, match="max_rms_mm"):
        fit_samples({**data, "encoder": enc, "pixel": px}, cfg)
    px[3] = np.nan
    with pytest.raises(RegistrationError, match="only 11 grid points"):
        fit_samples({**data, "encoder": enc, "pixel": px}, cfg)


# --- the sim ------------------------------------------------------------------------------------
def test_sim_marker_offset_agrees_with_the_renderer() -> None:
    from deploy.rig.register import SIM_MARKER_OFFSET_MM
    from sim2d.render import Fiducial

    assert np.allclose(SIM_MARKER_OFFSET_MM, Fiducial().offset_mm(), atol=1e-12)


def test_register_on_sim_matches_the_true_camera_and_round_trips(tmp_path) -> None:
    import sim2d

    out = tmp_path / "reg" / "registration.toml"
    cfg = RegistrationConfig(
        instrument="ideal", camera="mount_left", seed=3, nx=4, ny=3, approaches=2, out=out
    )
    reg = register(cfg)
    true = sim2d.PegWorld("ideal", seed=3, camera="mount_left", render=False).judge
    board = np.array([[x, y] for x in np.linspace(0, 101, 8) for y in np.linspace(0, 63, 6)])
    truth_px = apply_affine(true.camera_affine(), board)

    def rms(a: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum((apply_affine(a, board) - truth_px) ** 2, axis=1))))

    assert reg.points == 12 and reg.samples == 24 and reg.rms_px < 1.0
    assert rms(reg.robot_to_px) < 1.0 and rms(reg.board_to_px) < 1.0
    assert np.allclose(reg.board_to_robot[:, :2], np.eye(2), atol=0.01)
    # the sim is read as an RGB-D camera, as a real one is: the 3-D camera pose is fitted too
    # (the ball is not in the height image, so its depth is the surface under it: < 2 mm)
    assert reg.camera_to_robot is not None and reg.rms_3d_mm < 2.0 and reg.notes == ""
    back = load_registration(out)
    assert np.allclose(back.robot_to_px, reg.robot_to_px) and back.points == 12
    assert np.allclose(back.board_to_robot, reg.board_to_robot) and back.date == reg.date
    text = out.read_text().replace("points = 12", "points = 1")
    (tmp_path / "bad.toml").write_text(text)
    with pytest.raises(RegistrationError, match=r"bad.toml: \[registration\].points"):
        load_registration(tmp_path / "bad.toml")


# --- the dVRK over the fake ---------------------------------------------------------------------
DCFG = DvrkConfig(origin_m=(-0.05, 0.02), z_travel_m=-0.10, z_grasp_m=-0.115)


def dvrk_rig(offset=(0.0, 0.0), pinhole=None) -> tuple[Rig, DvrkRobot, FakeDvrk]:
    import deploy.robot.fake_dvrk as kdl

    clock = FakeClock(10.0)
    fake = FakeDvrk(
        initial_frame=PsmMapping(DCFG, kdl).to_psm(50.0, 70.0, 0.0, DCFG.z_travel_m),
        time_fn=clock.now,
        sleep_fn=clock.advance,
    )
    robot = DvrkRobot(DCFG, modules=fake, threaded=False, time_fn=clock.now)
    robot.connect()

    def read():  # a camera that sees the ball where the measured pose puts it
        p = robot.encoder_pose()
        if pinhole is not None:  # an RGB-D camera: (R, t) robot = R cam + t, intrinsics k
            r, t, k = pinhole
            cam = (np.array([p.x, p.y, 0.0]) - t) @ r
            uv = project(cam[None], k)[0]
            depth = np.full((544, 832), cam[2], np.float32)
            return ball_image(tuple(uv), shape=(544, 832)), None, depth, k
        return (
            ball_image(apply_affine(A_TRUE, np.array([p.x, p.y]) + offset), shape=(544, 832)),
            None,
            None,
            None,
        )

    def sleep(dt: float) -> None:
        end = clock.now() + dt
        while clock.now() < end:
            clock.advance(0.005)
            robot.servo_step()

    return Rig(robot, read, sleep, clock.now, close=robot.disconnect), robot, fake


def test_register_over_fake_dvrk_recovers_the_camera_map() -> None:
    rig, robot, fake = dvrk_rig(offset=(1.0, 2.0))
    cfg = RegistrationConfig(
        backend="dvrk", nx=4, ny=3, approaches=2, marker_offset_mm=(1.0, 2.0), speed_mm_s=20.0
    )
    reg = register(cfg, rig=rig)
    grid = np.array([[x, y] for x in range(0, 101, 10) for y in range(0, 64, 9)], float)
    err = apply_affine(reg.robot_to_px, grid) - apply_affine(A_TRUE, grid)
    assert np.abs(err).max() < 0.15 and reg.rms_px < 0.1
    assert reg.board_to_px is None and "board frame not fitted" in reg.notes
    assert fake.psm.commands("servo_cp") and robot.psm is None  # moved, then disconnected


def test_register_over_fake_dvrk_stops_and_holds_when_clipped() -> None:
    rig, robot, fake = dvrk_rig()
    cfg = RegistrationConfig(
        backend="dvrk", nx=4, ny=3, approaches=2, y_mm=(4.0, 75.0), limits_mm=(-8, 109, -8, 80)
    )
    with pytest.raises(RegistrationError, match="clipped"):
        register(cfg, rig=rig)
    assert fake.psm.commands("servo_cp")  # hold re-sent the setpoint


# --- the CLI ------------------------------------------------------------------------------------
def test_cli_register_and_perceive(tmp_path) -> None:
    import json

    from deploy.cli import main

    reg = tmp_path / "r.toml"
    args = ["register", "--instrument", "ideal", "--sim-camera", "mount_right", "--nx", "4"]
    args += [
        "--ny",
        "3",
        "--approaches",
        "2",
        "--out",
        str(reg),
        "--json",
        str(tmp_path / "r.json"),
    ]
    assert main(args) == 0
    assert json.loads((tmp_path / "r.json").read_text())["points"] == 12
    assert main(["register", "--nx", "2", "--ny", "2", "--out", str(reg)]) == 2  # < 12 points
    out = tmp_path / "o.png"
    args = ["perceive", "--camera", "mount_right", "--registration", str(reg), "--out", str(out)]
    assert main([*args, "--json", str(tmp_path / "p.json")]) == 0
    found = json.loads((tmp_path / "p.json").read_text())
    assert len(found["pegs_seen"]) == 12 and len(found["blocks"]) == 6
    assert cv2.imread(str(out)).shape == (544, 832, 3)
    # eval takes the registration's board_to_px as the vision prior, and only with vision
    from deploy.rig.sim import SimSession
    from deploy.trials.eval import EvalConfig, _registered_prior

    prior = _registered_prior(EvalConfig(perception="vision", registration=str(reg)))
    assert np.allclose(prior, load_registration(reg).board_to_px)
    session = SimSession.make("A", 0, perception="vision", camera="mount_right", prior=prior)
    assert np.allclose(session.vision.prior, prior) and len(session.perceive().blocks) == 6
    assert main(["eval", "--perception", "truth", "--registration", str(reg), "--trials", "1"]) == 2


def test_fit_samples_adds_the_3d_camera_pose_when_depth_is_given() -> None:
    cfg = RegistrationConfig(nx=4, ny=3, approaches=2, marker_offset_mm=(0.0, 0.0))
    r = np.random.default_rng(4)
    enc = np.repeat(r.uniform([0, 0], [90, 45], (12, 1, 2)), 2, axis=1)
    robot3 = np.concatenate([enc, np.zeros((12, 2, 1))], axis=2)
    rr, t = rot([0.1, 1.0, 0.2], 3.0), np.array([10.0, -5.0, 420.0])
    cam = (robot3 - t) @ rr  # camera points such that robot = R cam + t
    data = {"encoder": enc, "pixel": apply_affine(A_TRUE, enc), "xyz": cam}
    reg = fit_samples(data, cfg)
    assert np.allclose(reg.camera_to_robot[0], rr) and np.allclose(reg.camera_to_robot[1], t)
    assert reg.rms_3d_mm < 1e-9


def test_a_move_that_never_finishes_stops_the_run_and_holds() -> None:
    from deploy.core.interfaces import Pose

    class Stuck:
        held = 0

        def move_to(self, pose, speed=None):
            return pose

        def is_busy(self):
            return True

        def commanded_pose(self):
            return Pose(50.0, 30.0)

        def hold(self):
            self.held += 1

    clock = FakeClock()
    robot = Stuck()
    rig = Rig(robot, lambda: (None, None, None, None), clock.advance, clock.now)
    cfg = RegistrationConfig(nx=4, ny=3, approaches=2, move_timeout_s=1.0)
    with pytest.raises(RegistrationError, match="move_timeout_s"):
        register(cfg, rig=rig)
    assert robot.held == 1


def test_register_over_fake_dvrk_with_an_rgbd_camera_fits_the_3d_pose() -> None:
    r = rot([0.05, 0.1, 1.0], 0.4) @ np.diag([1.0, -1.0, -1.0])  # looking down, turned
    t = np.array([40.0, 30.0, 400.0])
    k = (900.0, 900.0, 416.0, 272.0)
    rig, _, _ = dvrk_rig(pinhole=(r, t, k))
    cfg = RegistrationConfig(backend="dvrk", nx=4, ny=3, approaches=2, marker_offset_mm=(0, 0))
    reg = register(cfg, rig=rig)
    rr, tt = reg.camera_to_robot
    assert np.allclose(rr, r, atol=2e-3) and np.allclose(tt, t, atol=1.0)
    assert reg.rms_3d_mm < 0.1 and "3-D" not in reg.notes


def test_the_dvrk_rig_reads_depth_and_intrinsics_through_the_height_camera() -> None:
    """The production read (``camera_rig``, what ``dvrk_rig`` builds) hands the depth, the
    intrinsics and the height of an RGB-D camera to the fit, not just its colour."""
    import sim2d
    from deploy.rig.register import camera_rig, frame_parts
    from deploy.rig.sim_dvrk import SimRgbdCamera
    from deploy.vision.rgbd import RgbdHeightCamera

    world = sim2d.PegWorld("A", seed=3, depth=True)
    camera = RgbdHeightCamera(SimRgbdCamera(world), world.camera.affine)
    rgb, height, depth, intr = frame_parts(camera.read())
    assert rgb.shape == (544, 832, 3) and height.shape == depth.shape == (544, 832)
    assert intr.width == 832 and np.isfinite(depth).mean() > 0.9
    rig = camera_rig(world.robot, camera, lambda dt: None, lambda: world.t)
    assert all(part is not None for part in rig.read()) and rig.prior is not None


def test_perceive_on_the_dvrk_backend_reads_one_rgbd_frame(tmp_path) -> None:
    import sim2d
    from deploy.rig.sim_dvrk import SimRgbdCamera
    from deploy.vision.overlay import PerceiveConfig, perceive_overlay
    from deploy.vision.registration import Registration, write_registration

    world = sim2d.PegWorld("A", seed=3, camera="mount_right", depth=True)
    world.stage.teleport_tool(sim2d.Pose(50.7, 72.0))
    a = np.asarray(world.judge.camera_affine())  # a registration that found the true map
    ident = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    reg = Registration(
        a, 0.1, 0.01, 12, 24, "2026-01-01T00:00:00Z", "dvrk",
        board_to_px=a, board_residual_mm=0.02, board_to_robot=ident,
    )  # fmt: skip
    path = write_registration(reg, tmp_path / "r.toml")
    cfg = PerceiveConfig(out=tmp_path / "o.png", backend="dvrk", registration=path)
    found = perceive_overlay(cfg, reader=SimRgbdCamera(world))
    truth = {b.peg_id for b in world.judge.blocks() if b.peg_id is not None}
    assert len(found["pegs_seen"]) == 12 and {b["peg_id"] for b in found["blocks"]} == truth
    assert cv2.imread(str(tmp_path / "o.png")).shape == (544, 832, 3)
    with pytest.raises(ValueError, match="needs --registration"):
        perceive_overlay(PerceiveConfig(out=tmp_path / "x.png", backend="dvrk"))
    with pytest.raises(ValueError, match="needs an RGB-D camera"):
        perceive_overlay(
            PerceiveConfig(
                out=tmp_path / "x.png", backend="dvrk", camera="opencv:0", registration=path
            )
        )
