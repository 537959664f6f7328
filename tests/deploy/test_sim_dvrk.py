"""The whole robot path without hardware: crtk adapter -> frame map -> RGB-D camera ->
perception -> coarse plan -> servo -> daemon, over a fake dVRK wired to the simulator.

One setup per module (registration is the slow part): instrument A, a non-default camera
mount, and an arm placed 1.5 mm off the frame map the adapter is given.
"""

from __future__ import annotations

import http.client
import json
import math
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from deploy.daemon import Daemon, ServeConfig, session_config_from_args
from deploy.daemon.session import dvrk_session
from deploy.policy.onnx_policy import OnnxEnsemble
from deploy.rig.register import RegistrationConfig, register, sim_dvrk_rig_for
from deploy.rig.sim_dvrk import sim_dvrk_rig
from deploy.trials.trial import pick
from deploy.trials.vision_trial import map_pose
from deploy.vision.perception import VisionObservation
from deploy.vision.registration import load_registration
from deploy.vision.rgbd import RgbdFrame, RgbdHeightCamera

FRAME_ERROR_MM = (1.5, -1.0)


@pytest.fixture(scope="module")
def setup(tmp_path_factory, assets_dir):
    rig = sim_dvrk_rig(
        "A", seed=5, camera="mount_left", frame_error_mm=FRAME_ERROR_MM, fiducial=True
    )
    out = tmp_path_factory.mktemp("reg") / "registration.toml"
    cfg = RegistrationConfig(backend="dvrk", out=out, nx=4, ny=3, approaches=2, speed_mm_s=30.0)
    t0 = time.perf_counter()
    register(cfg, rig=sim_dvrk_rig_for(rig))
    rig.world.renderer.fiducial = None  # the ball comes off the shaft before the trials
    reg = load_registration(out)
    policy = OnnxEnsemble(str(assets_dir / "regress_A_k4.onnx"))
    camera = RgbdHeightCamera(rig.camera, reg.robot_to_px)
    session = dvrk_session(rig.robot, camera, rig.clock, policy, reg)
    return {
        "rig": rig,
        "reg": reg,
        "path": out,
        "session": session,
        "reg_s": time.perf_counter() - t0,
    }


def _request(d: Daemon, method: str, path: str, body: dict | None = None) -> tuple[int, dict]:
    conn = http.client.HTTPConnection("127.0.0.1", d.address[1], timeout=10)
    data = None if body is None else json.dumps(body).encode()
    conn.request(method, path, body=data, headers={"Content-Type": "application/json"})
    r = conn.getresponse()
    out = r.status, json.loads(r.read() or b"{}")
    conn.close()
    return out


def _run_job(d: Daemon, path: str, body: dict, timeout_s: float = 240.0) -> dict:
    status, job = _request(d, "POST", path, body)
    assert status == 202, job
    deadline = time.monotonic() + timeout_s
    while job["state"] == "running":
        assert time.monotonic() < deadline, "job did not finish"
        time.sleep(0.05)
        job = _request(d, "GET", f"/jobs/{job['id']}")[1]
    return job


def test_registration_on_the_fake_measures_the_frame(setup) -> None:
    reg, rig = setup["reg"], setup["rig"]
    assert reg.backend == "dvrk" and reg.points == 12 and reg.rms_mm < 0.8
    # depth reached the fit through the RGB-D camera: the 3-D camera pose and its residual
    assert reg.camera_to_robot is not None and reg.rms_3d_mm < 2.0, reg.notes
    assert "3-D" not in reg.notes and "board frame" not in reg.notes
    assert reg.board_to_px is not None and reg.board_residual_mm < 0.1
    assert reg.camera_to_robot is not None and reg.rms_3d_mm < 1.5  # depth + intrinsics: 3-D
    # robot_to_px maps what the encoders say to where the camera sees the tip: the arm's
    # placement error is in it (a board point sits FRAME_ERROR_MM away in the robot frame,
    # up to the instrument's few-mm static cable error)
    p = np.array([50.0, 30.0])
    robot = reg.board_to_robot[:, :2] @ p + reg.board_to_robot[:, 2]
    assert np.linalg.norm(robot - (p - FRAME_ERROR_MM)) < 3.0
    assert rig.fake.psm.servo_jumps == 0 and rig.robot.clips["workspace"] == 0


def test_the_fake_arm_drives_the_simulated_instrument(setup) -> None:
    rig = setup["rig"]
    enc = rig.robot.encoder_pose()
    sim = rig.world.robot.encoder_pose()
    # the adapter's robot frame is the board frame shifted by the placement error
    assert (
        math.hypot(enc.x - (sim.x - FRAME_ERROR_MM[0]), enc.y - (sim.y - FRAME_ERROR_MM[1])) < 1e-6
    )
    assert rig.camera.read().depth_mm.shape == rig.world.camera.shape


def test_full_trial_over_http_then_subtasks(setup) -> None:
    rig, session = setup["rig"], setup["session"]
    assert session.servo.cfg.reapproach_mm == 0.0  # off on the dVRK unless asked for
    d = Daemon(ServeConfig(port=0), session).start()
    sim_t0 = rig.world.t
    try:
        t0 = time.perf_counter()
        job = _run_job(d, "/trial", {"seed": 0})
        trial_s = time.perf_counter() - t0
        assert job["state"] == "done", job
        s = job["result"]["summary"]
        assert job["result"]["status"] == "done" and s["stopped"] == []
        assert s["transfers_attempted"] == 12 and s["transfers_succeeded"] >= 11, s
        # the referee (camera + jaw) agrees with the simulator's judge
        ev = rig.world.judge.events()
        assert s["picks_succeeded"] == sum(e["event"] == "grasp" for e in ev)
        drops = sum(e["event"] == "drop" and e["outcome"] == "on_peg" for e in ev)
        assert s["places_succeeded"] == drops
        assert rig.fake.psm.servo_jumps == 0 and rig.robot.clips["workspace"] == 0

        # single subtasks: pick a block seen on the left, place it on a free right peg
        obs = session.perceive_fn()
        b = next(b for b in obs.blocks if b.peg_id == 0)
        job = _run_job(d, "/subtask", {"kind": "pick", "block": b.block_id})
        assert job["state"] == "done" and job["result"]["success"], job
        assert rig.world.judge.held_block() is not None
        job = _run_job(d, "/subtask", {"kind": "place", "peg": 6})
        assert job["state"] == "done" and job["result"]["success"], job
        held = [x for x in rig.world.judge.blocks() if x.peg_id == 6]
        assert len(held) == 1 and held[0].state == "on_peg"
        # one session of more than a minute of arm time: crtk's handles expire after 30 s
        # (the fake raises if one is polled then), so none may be kept and polled
        assert rig.world.t - sim_t0 > 60.0, rig.world.t - sim_t0
        print(f"registration {setup['reg_s']:.1f} s, trial {trial_s:.1f} s")
    finally:
        d.close("test end")


class _Blind:
    """An RGB-D reader whose depth has no return at all (a covered sensor)."""

    def __init__(self, inner) -> None:
        self.inner = inner

    def read(self) -> RgbdFrame:
        f = self.inner.read()
        return replace(f, depth_mm=np.full_like(f.depth_mm, np.nan))


def test_a_refused_frame_stops_the_trial_without_motion(setup) -> None:
    rig, reg = setup["rig"], setup["reg"]
    if rig.robot.psm is None:  # the daemon test's shutdown disconnected the arm
        rig.robot.connect()
    good = RgbdHeightCamera(rig.camera, reg.robot_to_px)
    good.read()  # fits the board plane
    blind = RgbdHeightCamera(_Blind(rig.camera), reg.robot_to_px, plane=good.plane)
    session = dvrk_session(rig.robot, blind, rig.clock, setup["session"].policy, reg)
    sent = len(rig.fake.psm.commands("servo_cp"))
    before = rig.robot.commanded_pose()
    where = rig.fake.psm.setpoint_cp()[0].p
    out = session.run_trial(seed=1, abort=threading.Event())
    assert out["status"] == "stopped" and "board" in out["reason"].lower(), out
    held = rig.fake.psm.commands("servo_cp")[sent:]  # no motion: only holds where it was
    assert held and all((c[2].p - where).Norm() < 1e-9 for c in held)
    assert rig.fake.psm.commands("move_cp") == []
    assert rig.robot.commanded_pose() == before


def test_pick_of_a_block_never_seen_fails_before_moving() -> None:
    class Robot:
        moved = False

        def hold(self) -> None: ...

    class Coarse:
        robot = Robot()

        class cfg:
            preferred_roll = 0.0

        def approach_pick(self, plan) -> None:
            Robot.moved = True

    empty = VisionObservation(np.zeros((12, 2)), [], None)
    rec, plan = pick(Coarse(), lambda: empty, None, block_id=3, peg_id=3)
    assert not rec.success and plan is None and not Robot.moved
    assert rec.correction["status"] == "not_seen" and "block 3" in rec.correction["reason"]


def test_map_pose_turns_yaw_with_the_frame() -> None:
    a = np.array([[0.0, -1.0, 5.0], [1.0, 0.0, -2.0]])  # +90 deg and a shift
    x, y, yaw = map_pose(a, 1.0, 0.0, 0.1)
    assert (x, y) == pytest.approx((5.0, -1.0)) and yaw == pytest.approx(0.1 + math.pi / 2)


def test_serve_reads_the_registration(setup) -> None:
    import argparse

    from deploy.daemon import add_serve_args
    from deploy.vision.camera import load_camera_config

    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers()
    add_serve_args(sub)
    args = ap.parse_args(
        ["serve", "--model", "m.onnx", "--backend", "dvrk", "--registration", str(setup["path"])]
    )
    hw = session_config_from_args(args).hardware
    assert hw.registration == setup["path"]
    cam = load_camera_config(setup["path"])  # a registration file is a camera config too
    assert np.allclose(cam.affine, setup["reg"].robot_to_px)


def test_serve_sim_dvrk_rehearses_the_robot_path(assets_dir) -> None:
    """`ivs-deploy serve --backend sim-dvrk`: registration on the fake arm, then the dVRK session
    (the same code as on the robot PC) runs a pick of a perceived block."""
    import threading

    from deploy.daemon.session import SessionConfig, build_session

    t0 = time.perf_counter()
    s = build_session(
        SessionConfig(model=str(assets_dir / "regress_A_k4.onnx"), backend="sim-dvrk", sim_seed=7)
    )
    try:
        assert s.status()["backend"] == "dvrk" and s.servo.cfg.on_uncertain == "hold"
        assert s.servo.cfg.reapproach_mm == 0.0  # off on the dVRK path unless asked for
        r = s.run_subtask(kind="pick", peg=None, block=0, abort=threading.Event())
        assert r["status"] == "done" and r["success"], r
    finally:
        s.close()
    assert time.perf_counter() - t0 < 120
