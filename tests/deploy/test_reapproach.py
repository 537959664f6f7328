"""The servo's re-approach: a tool the approach left far from its goal is seen in the full frame
and the setpoint shifted by what is seen, within the servo's limits; otherwise nothing moves."""

from __future__ import annotations

import argparse
import threading

import numpy as np
import pytest
from test_servo import GOAL, LOOP, START, GoalPolicy, PointRobot, identity_pre

import deploy.cli
from deploy.core.clock import FakeClock
from deploy.core.interfaces import Frame
from deploy.daemon.args import add_serve_args, session_config_from_args
from deploy.daemon.session import SessionConfig, daemon_servo_config
from deploy.policy.servo import ServoConfig, run_correction
from sim2d.render import CameraModel, Look, Renderer

CAM = CameraModel()


class RenderedCamera:
    """sim2d's renderer (neutral look, no blocks) drawing the robot's true tip, or no tool."""

    def __init__(self, clock: FakeClock, robot: PointRobot, tool: bool = True, hook=None) -> None:
        self.clock, self.robot, self.tool, self.hook = clock, robot, tool, hook
        self.renderer = Renderer(CAM, Look.neutral())
        self.seq = 0
        self.reads = 0

    def read(self) -> Frame:
        if self.hook:
            self.hook(self.reads)
        self.reads += 1
        self.seq += 1
        x, y = self.robot.tip() if self.tool else (500.0, 500.0)
        rgb = self.renderer.render([], (float(x), float(y), START.roll), 0.0, 1.0)
        return Frame(rgb, self.clock.now(), self.seq)

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        return CAM.world_to_pixel(xy)


def correct(offset, kind="pick", tool=True, hook=None, **cfg):
    """One correction from START with the tip ``offset`` mm off the setpoint; the policy steps
    the true tip to GOAL (the fake robot keeps its offset while it moves)."""
    clock = FakeClock(100.0)
    robot = PointRobot(clock, offset=offset)
    cam = RenderedCamera(clock, robot, tool, hook)
    abort = threading.Event()
    if hook is not None:
        cam.hook = lambda i: hook(i, abort)
    res = run_correction(
        robot, cam, GoalPolicy(robot), identity_pre, (0, 0), kind, clock=clock,
        cfg=ServoConfig(**cfg), abort=abort,
    )  # fmt: skip
    return res, robot


def first_shift(robot: PointRobot) -> np.ndarray:
    return robot.moves[0][1].xy() - START.xy()


def test_a_far_tip_is_seen_and_the_setpoint_shifted_back_by_it() -> None:
    offset = np.array([9.0, -5.0])  # 10.3 mm: the approach left the tool outside the crop
    res, robot = correct(offset)
    assert res.seen_error_mm is not None and abs(res.seen_error_mm - np.hypot(9, 5)) < 1.5
    assert res.reapproach_moves == 1  # 3 mm short of the goal is inside the 6 mm gate
    # moved by minus what it saw, stopping reapproach_short_mm short of it
    short = ServoConfig().reapproach_short_mm
    want = -offset * (1 - short / np.linalg.norm(offset))
    assert np.linalg.norm(first_shift(robot) - want) < 1.5
    assert robot.moves[0][2] == ServoConfig().reapproach_speed_mm_s
    assert abs(res.reapproach_distance_mm - np.linalg.norm(want)) < 1.5
    # the loop then runs from there as usual and ends at the goal
    assert res.outcome == "terminated" and np.linalg.norm(robot.tip() - GOAL) < 1.0
    assert res.trace[0].event == "reapproach"


def test_the_whole_error_when_asked_and_a_second_shift_when_one_is_not_enough() -> None:
    offset = np.array([9.0, -5.0])
    res, robot = correct(offset, reapproach_short_mm=0.0)
    assert res.reapproach_moves == 1 and np.linalg.norm(first_shift(robot) + offset) < 1.5
    # an exact robot: one shift leaves reapproach_short_mm, inside any larger gate
    res, robot = correct(np.array([14.0, 0.0]), reapproach_mm=2.0, reapproach_short_mm=1.0)
    after = robot.moves[0][1].xy() + [14.0, 0.0]  # the tip once the shift ended
    assert res.reapproach_moves == 1 and abs(np.linalg.norm(after - START.xy()) - 1) < 0.8


class StretchRobot(PointRobot):
    """A cable that stretches: the tip moves only 60 % of what the setpoint moves."""

    def tip(self) -> np.ndarray:
        p = self._now_pose().xy()
        return START.xy() + 0.6 * (p - START.xy()) + self.offset


def test_a_second_look_measures_what_the_first_shift_left() -> None:
    clock = FakeClock(100.0)
    robot = StretchRobot(clock, offset=np.array([8.0, 0.0]))
    cam = RenderedCamera(clock, robot)
    cfg = ServoConfig(reapproach_short_mm=0.0, reapproach_mm=2.0, time_limit_s=4.0)
    res = run_correction(
        robot, cam, GoalPolicy(robot), identity_pre, (0, 0), "pick", clock=clock, cfg=cfg
    )
    # 8 mm seen, shifted 8 -> the tip moved 4.8, 3.2 left > 2: a second shift of 3.2 more
    assert res.reapproach_moves == 2
    assert np.linalg.norm(first_shift(robot) + [8.0, 0.0]) < 1.0
    second = robot.moves[1][1].xy() - robot.moves[0][1].xy()
    assert np.linalg.norm(second + [3.2, 0.0]) < 1.0
    # the bound: never more than reapproach_moves shifts, whatever is left
    robot = StretchRobot(clock, offset=np.array([14.0, 0.0]))
    cam = RenderedCamera(clock, robot)
    cfg = ServoConfig(
        reapproach_short_mm=0.0, reapproach_mm=1.0, reapproach_moves=1, time_limit_s=4.0
    )
    res = run_correction(
        robot, cam, GoalPolicy(robot), identity_pre, (0, 0), "pick", clock=clock, cfg=cfg
    )
    assert res.reapproach_moves == 1


def test_within_the_gate_nothing_moves_before_the_loop() -> None:
    res, robot = correct(np.array([2.0, 1.0]))
    assert res.reapproach_moves == 0 and res.seen_error_mm is not None
    assert res.seen_error_mm < 4.0
    assert all(t.event != "reapproach" for t in res.trace)


def test_no_tool_in_view_leaves_the_setpoint_to_the_loop() -> None:
    res, robot = correct(np.array([9.0, -5.0]), tool=False, time_limit_s=0.5)
    assert res.reapproach_moves == 0 and res.seen_error_mm is None


def test_off_for_places_by_default_and_when_the_gate_is_zero() -> None:
    for kind, cfg in (("place", {}), ("pick", {"reapproach_mm": 0.0})):
        res, _ = correct(np.array([9.0, -5.0]), kind=kind, time_limit_s=0.5, **cfg)
        assert res.reapproach_moves == 0 and res.seen_error_mm is None
    assert LOOP.reapproach_mm == 0.0


def test_the_shift_stays_inside_the_radius_disk() -> None:
    res, robot = correct(np.array([16.0, 0.0]), radius_mm=6.0, time_limit_s=2.0)
    assert res.reapproach_moves >= 1 and res.radius_clips >= 1
    for _, pose, _ in robot.moves:
        assert np.linalg.norm(pose.xy() - START.xy()) <= 6.0 + 1e-9


def test_abort_during_the_re_approach_moves_nothing_more() -> None:
    def hook(i: int, abort: threading.Event) -> None:
        if i == 1:  # the frame after the first shift
            abort.set()

    res, robot = correct(np.array([9.0, -5.0]), hook=hook)
    assert res.outcome == "aborted" and res.reapproach_moves == 1 and len(robot.moves) == 1
    assert res.updates == 0


def test_the_time_limit_bounds_the_re_approach() -> None:
    # a shift at 0.5 mm/s takes 20 s; the correction ends at its 1 s limit, holding
    res, robot = correct(np.array([9.0, -5.0]), reapproach_speed_mm_s=0.5, time_limit_s=1.0)
    assert res.outcome == "timeout" and res.updates == 0
    assert res.time_s <= 1.0 + 0.11 and robot.holds


def test_config_is_checked() -> None:
    for field, bad in (
        ("reapproach_mm", -1.0),
        ("reapproach_short_mm", float("nan")),
        ("reapproach_moves", -1),
        ("reapproach_speed_mm_s", 0.0),
    ):
        with pytest.raises(ValueError, match=field):
            ServoConfig(**{field: bad})
    with pytest.raises(ValueError, match="reapproach_subtasks"):
        ServoConfig(reapproach_subtasks="pick")


def test_eval_flag_and_the_daemon_defaults(capsys) -> None:
    assert deploy.cli.main(["eval", "--reapproach", "-1", "--trials", "1"]) == 2
    assert "--reapproach" in capsys.readouterr().err
    a = deploy.cli.build_parser().parse_args(
        ["eval", "--policy", "ivs", "--model", __file__, "--reapproach", "0"]
    )
    assert deploy.cli._eval_config(a).extra["reapproach_mm"] == 0.0
    # the daemon: on at the servo's default in sim, off on the dVRK unless asked for
    assert SessionConfig(model="m").servo_config().reapproach_mm == ServoConfig.reapproach_mm
    assert SessionConfig(model="m", backend="dvrk").servo_config().reapproach_mm == 0.0
    assert daemon_servo_config("dvrk").reapproach_mm == 0.0
    assert daemon_servo_config("sim").record_trace is False
    on = SessionConfig(model="m", backend="dvrk", reapproach_mm=5.0).servo_config()
    assert on.reapproach_mm == 5.0 and on.record_trace is False
    with pytest.raises(ValueError, match="reapproach_mm"):
        SessionConfig(model="m", reapproach_mm=float("nan"))
    p = add_serve_args(argparse.ArgumentParser())
    args = p.parse_args(["--model", "m.onnx", "--reapproach", "4"])
    assert session_config_from_args(args).reapproach_mm == 4.0
