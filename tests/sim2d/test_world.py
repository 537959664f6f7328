"""The instrument's cable behaviour, the robot/judge separation, grasping and determinism."""

import dataclasses
import math

import numpy as np
import pytest

from sim2d import PegWorld, Pose, load_profile
from sim2d import geometry as g


def _pure_backlash(dead_band=0.5, lag=0.3):
    p = load_profile("ideal")
    return dataclasses.replace(p, name="bl", dead_band_mm=dead_band, friction_lag_mm=lag)


def _settle_error(world, goal):
    world.robot.move_to(goal)
    world.clock.sleep(6.0)
    return world.judge.tip_error()


def test_dead_band_shows_on_reversal():
    w = PegWorld(_pure_backlash(0.5, 0.3), seed=0, render=False)
    e_right = _settle_error(w, Pose(70.0, 40.0))
    e_left = _settle_error(w, Pose(40.0, 40.0))
    # The tip lags behind the motion: left of the setpoint after moving right, and vice versa.
    assert e_right[0] < -0.3 and e_left[0] > 0.3
    assert abs(e_right[0] - e_left[0]) > 0.8  # a reversal costs about twice the lag
    # Settled lag is bounded by the dead band plus friction lag.
    assert abs(e_right[0]) <= 0.5 + 0.3 + 0.05
    # A reversal smaller than the dead band does not move the tip at all.
    tip_before = w.judge.tip_pose().xy()
    w.robot.move_to(Pose(40.3, 40.0))
    w.clock.sleep(1.0)
    assert np.linalg.norm(w.judge.tip_pose().xy() - tip_before) < 0.05


def test_ideal_instrument_has_no_error():
    w = PegWorld("ideal", seed=0, render=False)
    for goal in [Pose(20, 20), Pose(80, 50, 0.5), Pose(30, 40, -0.3)]:
        assert np.linalg.norm(_settle_error(w, goal)) < 0.05


def test_static_effects_follow_the_profile():
    p = dataclasses.replace(
        load_profile("ideal"),
        name="st",
        static_offset_mm=(1.0, -0.5),
        roll_offset_mm=1.0,
        roll_offset_phase_deg=0.0,
    )
    w = PegWorld(p, seed=0, render=False)
    e0 = _settle_error(w, Pose(50.7, 31.5, 0.0))
    e90 = _settle_error(w, Pose(50.7, 31.5, math.pi / 2))
    assert np.allclose(e0, (2.0, -0.5), atol=0.05)
    assert np.allclose(e90, (1.0, 0.5), atol=0.05)
    s = dataclasses.replace(load_profile("ideal"), name="str", stretch=-0.02)
    w = PegWorld(s, seed=0, render=False)
    e = _settle_error(w, Pose(50.7 + 40.0, 31.5))
    assert np.allclose(e, (-0.8, 0.0), atol=0.05)


def test_robot_api_hides_ground_truth():
    w = PegWorld("A", seed=0, render=False)
    public = {n for n in dir(w.robot) if not n.startswith("_")}
    assert not any(word in n for n in public for word in ("tip", "true", "judge", "block"))
    w.robot.move_to(Pose(30, 30))
    w.clock.sleep(6)
    enc = w.robot.encoder_pose()
    assert np.linalg.norm(enc.xy() - w.judge.tip_pose().xy()) > 0.5  # cables make it differ
    assert np.allclose(enc.xy(), (30, 30), atol=0.011)


def test_workspace_clipping_and_non_finite_moves():
    w = PegWorld("A", seed=0, render=False)
    applied = w.robot.move_to(Pose(1e4, -1e4, 10.0))
    x0, x1, y0, y1 = w.config.workspace_mm
    assert applied.x == x1 and applied.y == y0 and applied.roll == pytest.approx(math.pi)
    before = w.robot.commanded_pose()
    w.robot.hold()
    w.robot.move_to(Pose(float("nan"), 3.0))
    w.clock.sleep(0.5)
    assert w.robot.commanded_pose() == before


def _grasp_at(offset_normal, offset_along, instrument="ideal"):
    w = PegWorld(instrument, seed=0, render=False)
    b = w.judge.block(0)
    pts, rolls = g.grasp_points(b.x, b.y, b.yaw)
    normal = g.wall_normals(b.yaw)[0]
    n = np.array([math.cos(normal), math.sin(normal)])
    t = np.array([-n[1], n[0]])
    target = pts[0] + offset_normal * n + offset_along * t
    w.robot.move_to(Pose(float(target[0]), float(target[1]), float(rolls[0])))
    w.clock.sleep(6)
    for action in (
        lambda: w.robot.set_height(True),
        lambda: w.robot.set_jaw(False),
        lambda: w.robot.set_height(False),
    ):
        action()
        w.clock.sleep(1.0)
    return w


def test_grasp_inside_and_beyond_the_tolerance():
    assert _grasp_at(0.0, 0.0).judge.held_block() == 0
    assert _grasp_at(g.PICK_TOL_NORMAL_MM - 0.1, 0.0).judge.held_block() == 0
    assert _grasp_at(g.PICK_TOL_NORMAL_MM + 0.1, 0.0).judge.held_block() is None
    assert _grasp_at(0.0, g.PICK_TOL_ALONG_MM + 0.1).judge.held_block() is None


def test_grasp_error_carries_into_the_place():
    w = _grasp_at(0.0, 1.5)  # held 1.5 mm off along the wall
    b = w.judge.block(0)
    assert b.state == "in_jaws"
    peg = g.PEGS_MM[7]
    # Put the tool where a perfect grasp would seat the block: the block is 1.5 mm off.
    tip = w.judge.tip_pose()
    offset = tip.xy() - np.array([b.x, b.y])
    w.robot.move_to(Pose(*(peg + offset + np.array([0.0, 0.0])), tip.roll))
    w.clock.sleep(6)
    w.robot.set_jaw(True)
    w.clock.sleep(0.5)
    assert w.judge.block(0).state == "on_peg" and w.judge.block(0).peg_id == 7
    # Now a place 3 mm off fails visibly.
    w2 = _grasp_at(0.0, 0.0)
    b2 = w2.judge.block(0)
    off2 = w2.judge.tip_pose().xy() - np.array([b2.x, b2.y])
    w2.robot.move_to(Pose(*(peg + off2 + np.array([3.0, 0.0])), w2.judge.tip_pose().roll))
    w2.clock.sleep(6)
    w2.robot.set_jaw(True)
    w2.clock.sleep(0.5)
    assert w2.judge.block(0).state in ("on_peg_top", "on_board")


def test_same_seed_same_frames_and_outcomes():
    def run(seed):
        w = PegWorld("B", seed=seed)
        frames = []
        for goal in [Pose(20, 20, 0.2), Pose(60, 40, -0.3)]:
            w.robot.move_to(goal)
            w.clock.sleep(1.5)
            frames.append(w.camera.read().rgb.copy())
        return frames, w.judge.tip_pose(), w.perceive().pegs

    f1, t1, p1 = run(3)
    f2, t2, p2 = run(3)
    f3, t3, _ = run(4)
    assert all(np.array_equal(a, b) for a, b in zip(f1, f2, strict=True))
    assert t1 == t2 and np.array_equal(p1, p2)
    assert t1 != t3


def test_camera_frame_and_mapping():
    w = PegWorld("A", seed=0)
    f = w.camera.read()
    assert f.rgb.dtype == np.uint8 and f.rgb.ndim == 3 and f.rgb.shape[2] == 3
    uv = w.camera.world_to_pixel(g.PEGS_MM)
    assert np.all(uv[:, 0] > 0) and np.all(uv[:, 0] < f.rgb.shape[1])
    assert np.all(uv[:, 1] > 0) and np.all(uv[:, 1] < f.rgb.shape[0])
    ppm = np.linalg.norm(
        w.camera.world_to_pixel(np.array([10.0, 0])) - w.camera.world_to_pixel(np.array([0.0, 0]))
    )
    assert ppm == pytest.approx(75.0)
    w.clock.sleep(0.2)
    f2 = w.camera.read()
    assert f2.seq > f.seq and f2.t > f.t


def test_anisotropic_dead_band_acts_along_its_axis():
    p = dataclasses.replace(_pure_backlash(0.5, 0.3), lag_axis_deg=0.0, lag_cross_ratio=0.2)
    w = PegWorld(p, seed=0, render=False)
    jump_x = _settle_error(w, Pose(70.0, 40.0))[0] - _settle_error(w, Pose(40.0, 40.0))[0]
    jump_y = _settle_error(w, Pose(40.0, 55.0))[1] - _settle_error(w, Pose(40.0, 25.0))[1]
    assert abs(jump_x) > 0.8
    assert abs(jump_y) < 0.35 * abs(jump_x)
    iso = PegWorld(_pure_backlash(0.5, 0.3), seed=0, render=False)
    assert abs(_settle_error(iso, Pose(40.0, 55.0))[1]) > 0.3


def test_skew_rotates_displacements_about_the_reference():
    """A base rotation error: a move of d mm shows up turned by skew_deg at the tip."""
    p = dataclasses.replace(load_profile("ideal"), name="sk", skew_deg=2.0, stretch=0.01)
    w = PegWorld(p, seed=0, render=False)
    ref = np.asarray(p.stretch_ref_mm)
    w.robot.move_to(Pose(float(ref[0]), float(ref[1])))
    w.clock.sleep(6.0)
    start = w.judge.tip_pose().xy()
    assert np.allclose(start, ref, atol=0.02)  # no gain error at the reference point
    w.robot.move_to(Pose(float(ref[0]) + 30.0, float(ref[1])))
    w.clock.sleep(6.0)
    moved = w.judge.tip_pose().xy() - start
    b = math.radians(2.0)
    assert np.allclose(moved, 1.01 * 30.0 * np.array([math.cos(b), math.sin(b)]), atol=0.03)
