"""The correction loop's state machine on a fake clock, and every safety limit tripped on purpose."""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deploy.core.clock import FakeClock
from deploy.core.interfaces import Frame, Pose
from deploy.policy.onnx_policy import EnsembleOutput, vote
from deploy.policy.servo import (
    ServoConfig,
    VisualServo,
    check_preprocess,
    clip_step,
    clip_to_disk,
    preprocess_from_config,
    run_correction,
)

GOAL = np.array([52.0, 31.5])  # where the tip must end up
LOOP = ServoConfig(reapproach_mm=0.0)  # the loop alone: no re-approach reading frames first
START = Pose(50.0, 30.0, 0.3)


class PointRobot:
    """A setpoint that moves toward its target at ``speed`` on the fake clock; the tool tip sits
    at a fixed cable offset from it (what the camera sees and the encoders do not)."""

    def __init__(self, clock: FakeClock, start: Pose = START, offset=(0.0, 0.0)) -> None:
        self.clock = clock
        self._from = start
        self._to = start
        self._t0 = clock.now()
        self._speed = 10.0
        self.offset = np.asarray(offset, float)
        self.moves: list[tuple[float, Pose, float | None]] = []
        self.bases: list[Pose] = []  # the setpoint each move started from
        self.holds: list[float] = []

    def _now_pose(self) -> Pose:
        d = self._to.xy() - self._from.xy()
        n = float(np.linalg.norm(d))
        if n == 0:
            return self._to
        frac = min(1.0, (self.clock.now() - self._t0) * self._speed / n)
        p = self._from.xy() + frac * d
        return Pose(float(p[0]), float(p[1]), self._to.roll)

    def move_to(self, pose: Pose, speed: float | None = None) -> Pose:
        self._from = self._now_pose()
        self.bases.append(self._from)
        self._to = pose
        self._t0 = self.clock.now()
        self._speed = speed or 10.0
        self.moves.append((self.clock.now(), pose, speed))
        return pose

    def hold(self) -> None:
        self._from = self._to = self._now_pose()
        self.holds.append(self.clock.now())

    def commanded_pose(self) -> Pose:
        return self._now_pose()

    def encoder_pose(self) -> Pose:  # deliberately wrong: the loop must not use it
        return Pose(0.0, 0.0, 0.0)

    def tip(self) -> np.ndarray:
        return self._now_pose().xy() + self.offset

    def is_busy(self) -> bool:
        return self._now_pose() != self._to


class FakeCamera:
    """New frame each read (fresh sensor noise: a live camera never repeats an image), stamped
    now; ``script`` may replace frame i (None = missing, "raise" = read error, a Frame = that
    frame)."""

    def __init__(self, clock: FakeClock, script: dict | None = None, hook=None) -> None:
        self.clock, self.script, self.hook = clock, script or {}, hook
        self.reads = 0
        self.seq = 0
        self.rng = np.random.default_rng(0)

    def read(self) -> Frame | None:
        i = self.reads
        self.reads += 1
        if self.hook:
            self.hook(i)
        item = self.script.get(i, "ok")
        if item is None:
            return None
        if item == "raise":
            raise TimeoutError("no frame within one period")
        if isinstance(item, Frame):
            return item
        self.seq += 1
        rgb = self.rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
        return Frame(rgb, self.clock.now(), self.seq)

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        return np.asarray(xy, float) * 7.5


def identity_pre(rgb: np.ndarray, center: np.ndarray) -> np.ndarray:
    return rgb


def correct(robot, cam, pol, clock, kind: str = "pick", **cfg):
    """``run_correction`` on the identity preprocessing, peg at (0, 0), ``ServoConfig(**cfg)``;
    the loop alone unless ``reapproach_mm`` is given (tests/deploy/test_reapproach.py)."""
    cfg.setdefault("reapproach_mm", 0.0)
    return run_correction(
        robot, cam, pol, identity_pre, (0, 0), kind, clock=clock, cfg=ServoConfig(**cfg)
    )


class GoalPolicy:
    """A perfect ensemble: steps toward GOAL from the true tip, terminates within nu."""

    def __init__(self, robot: PointRobot, nu: float = 0.6, override: Callable | None = None):
        self.robot, self.nu, self.override = robot, nu, override
        self.queries = 0
        self.lambda_mm, self.rate_hz = 1.0, 10.0

    def query(self, crop: np.ndarray, subtask: str) -> EnsembleOutput:
        i = self.queries
        self.queries += 1
        if self.override is not None:
            out = self.override(i)
            if out is not None:
                return out
        d = GOAL - self.robot.tip()
        n = float(np.linalg.norm(d))
        a = d / n if n > 0 else np.zeros(2)
        p = 0.95 if n <= self.nu else 0.05
        return vote(np.tile(a, (4, 1)), np.full(4, p), 0.7, 3)


def const_policy(action, p: float = 0.0) -> GoalPolicy:
    pol = GoalPolicy(None)  # type: ignore[arg-type]
    pol.override = lambda i: vote(np.tile(np.asarray(action, float), (4, 1)), np.full(4, p), 0.7, 3)
    return pol


def setup(**robot_kw):
    clock = FakeClock(100.0)
    robot = PointRobot(clock, **robot_kw)
    return clock, robot, FakeCamera(clock)


# --- the state machine -------------------------------------------------------------------


def test_converges_and_terminates_from_commanded_pose() -> None:
    clock, robot, cam = setup()
    full = ServoConfig(pace=1.0)  # one whole step per tick
    res = run_correction(
        robot, cam, GoalPolicy(robot), identity_pre, (10, 10), "pick", clock=clock, cfg=full
    )
    assert res.outcome == "terminated" and res.terminated
    # 2.5 mm away, 1 mm steps, stop within 0.6 mm: 2 or 3 updates at 10 Hz.
    assert res.updates in (2, 3)
    assert res.time_s == pytest.approx(res.updates * 0.1)
    assert np.linalg.norm(robot.tip() - GOAL) <= 0.6 + 1e-9
    assert res.distance_mm == pytest.approx(res.updates * 1.0)
    assert [t.event for t in res.trace] == ["move"] * res.updates + ["terminate"]
    # every move: one tick apart, at step * rate = 10 mm/s so the tool never stops between ticks
    times = [m[0] for m in robot.moves]
    assert np.allclose(np.diff(times), 0.1) and all(
        m[2] == pytest.approx(10.0) for m in robot.moves
    )
    assert robot.moves[0][1].roll == START.roll  # roll kept
    assert robot.holds and robot.holds[-1] == clock.now()  # hold in finally
    assert res.start == START and res.faults == dict.fromkeys(res.faults, 0)
    assert res.timing["cycles"] == res.updates + 1
    d = res.to_dict()
    assert d["status"] == "terminated" and "trace" not in d


def test_default_pace_replaces_each_step_before_it_finishes() -> None:
    # The default pace moves 0.4 of a step per tick (the dVRK's pace): more, shorter updates,
    # and the distance is what the commanded pose really travelled, not the steps asked for.
    clock, robot, cam = setup()
    res = run_correction(robot, cam, GoalPolicy(robot), identity_pre, (10, 10), "pick", clock=clock)
    assert res.outcome == "terminated"
    assert all(m[2] == pytest.approx(4.0) for m in robot.moves)
    assert res.updates >= 5  # 2.5 mm at 0.4 mm per tick, stopping within 0.6 mm
    assert np.linalg.norm(robot.tip() - GOAL) <= 0.6 + 1e-9
    travelled = sum(
        float(np.linalg.norm(b.xy() - a.xy()))
        for a, b in zip([START, *robot.bases[1:]], [*robot.bases[1:], res.end], strict=True)
    )
    assert res.distance_mm == pytest.approx(travelled)
    assert res.distance_mm < res.updates * 1.0


def test_cable_offset_is_corrected_by_vision_not_encoders() -> None:
    clock, robot, cam = setup(offset=(-2.0, 1.0))  # tip 2 mm left, 1 mm up of the setpoint
    res = run_correction(robot, cam, GoalPolicy(robot), identity_pre, (0, 0), "place", clock=clock)
    assert res.outcome == "terminated"
    assert np.linalg.norm(robot.tip() - GOAL) <= 0.6 + 1e-9
    # the setpoint ended away from GOAL by about the cable offset: the loop closed on vision
    assert np.linalg.norm(robot.commanded_pose().xy() - GOAL) > 1.5


def test_terminate_on_first_tick_commands_nothing() -> None:
    clock, robot, cam = setup()
    res = run_correction(
        robot, cam, const_policy((1, 0), p=0.9), identity_pre, (0, 0), "pick", clock=clock
    )
    assert res.outcome == "terminated" and res.updates == 0 and res.time_s == 0.0
    assert robot.moves == []


def test_config_defaults_come_from_policy_metadata() -> None:
    pol = const_policy((1, 0), p=0.9)
    pol.rate_hz, pol.lambda_mm = 20.0, 0.5
    cfg = ServoConfig().resolve(pol)
    assert (cfg.rate_hz, cfg.step_mm, cfg.speed_mm_s) == (20.0, 0.5, 0.4 * 10.0)  # pace 0.4
    assert ServoConfig(pace=1.0).resolve(pol).speed_mm_s == 10.0
    cfg = ServoConfig(rate_hz=5.0, step_mm=2.0, speed_mm_s=3.0).resolve(pol)
    assert (cfg.rate_hz, cfg.step_mm, cfg.speed_mm_s) == (5.0, 2.0, 3.0)
    with pytest.raises(ValueError, match="radius_mm"):
        ServoConfig(radius_mm=0)
    with pytest.raises(ValueError, match="rate_hz"):
        ServoConfig(rate_hz=-1.0)


def test_rate_follows_config() -> None:
    clock, robot, cam = setup()
    pol = const_policy((0, 0))
    res = correct(robot, cam, pol, clock, "pick", rate_hz=20.0, time_limit_s=1.0)
    assert res.outcome == "timeout" and pol.queries == 20


# --- safety limits, each tripped on purpose ------------------------------------------------


def test_radius_limit_never_left() -> None:
    clock, robot, cam = setup()
    cfg = ServoConfig(radius_mm=3.0, time_limit_s=1.5)
    res = run_correction(
        robot, cam, const_policy((1, 0.2)), identity_pre, (0, 0), "pick", clock=clock, cfg=cfg
    )
    assert res.outcome == "timeout"
    assert res.radius_clips > 0
    for _, pose, _ in robot.moves:
        assert np.linalg.norm(pose.xy() - START.xy()) <= 3.0 + 1e-9
    assert np.linalg.norm(res.end.xy() - START.xy()) == pytest.approx(3.0, abs=1e-6)


def test_step_clip() -> None:
    clock, robot, cam = setup()
    cfg = ServoConfig(normalize_step=False, max_step_mm=0.8, time_limit_s=0.3, pace=1.0)
    res = run_correction(
        robot, cam, const_policy((5.0, 0.0)), identity_pre, (0, 0), "pick", clock=clock, cfg=cfg
    )
    assert res.step_clips == res.updates == 3
    assert res.distance_mm == pytest.approx(2.4)
    # step_mm larger than max_step_mm is clipped as well
    clock, robot, cam = setup()
    res = correct(
        robot,
        cam,
        const_policy((1.0, 0.0)),
        clock,
        "pick",
        step_mm=3.0,
        time_limit_s=0.1,
        pace=1.0,
    )
    assert res.step_clips == 1 and res.distance_mm == pytest.approx(1.5)


def test_timeout_is_a_recorded_failure() -> None:
    clock, robot, cam = setup()
    pol = const_policy((0.0, 0.0))  # never terminates, never moves
    res = correct(robot, cam, pol, clock, "place", time_limit_s=2.0)
    assert res.outcome == "timeout" and not res.terminated
    assert res.time_s == pytest.approx(2.0) and pol.queries == 20
    assert res.updates == 0 and {t.event for t in res.trace} == {"noop"}


def nan_output() -> EnsembleOutput:
    return vote(np.full((4, 2), np.nan), np.full(4, 0.9), 0.7, 3)


def test_nan_output_holds_then_recovers() -> None:
    clock, robot, cam = setup()
    pol = GoalPolicy(robot, override=lambda i: nan_output() if i in (1, 2) else None)
    res = run_correction(robot, cam, pol, identity_pre, (0, 0), "pick", clock=clock)
    assert res.outcome == "terminated"
    assert res.faults["invalid_output"] == 2
    events = [t.event for t in res.trace]
    assert events[1:3] == ["hold:invalid_output"] * 2
    # no command was sent on the NaN ticks; the robot was told to hold on each
    assert len(robot.moves) == res.updates
    assert len(robot.holds) >= 3  # two fault holds + the final one


def test_persistent_nan_ends_as_fault() -> None:
    clock, robot, cam = setup()
    pol = GoalPolicy(robot, override=lambda i: nan_output())
    res = correct(robot, cam, pol, clock, "pick", max_consecutive_faults=4)
    assert res.outcome == "fault" and res.faults["invalid_output"] == 4
    assert robot.moves == [] and "in a row (last: invalid_output)" in (res.error or "")


def test_stale_frames_hold() -> None:
    clock, robot, _ = setup()
    old = Frame(np.zeros((60, 80, 3), np.uint8), clock.now() - 1.0, 1000)  # a second old
    cam = FakeCamera(clock)
    repeated: dict = {}

    def hook(i: int) -> None:  # frame 2 repeats frame 1's seq (camera delivered nothing new)
        if i == 1:
            repeated[2] = Frame(np.zeros((60, 80, 3), np.uint8), clock.now() + 0.1, cam.seq + 1)

    cam.hook = hook
    cam.script = repeated
    cam.script[4] = old
    pol = const_policy((0.0, 0.0))
    res = correct(robot, cam, pol, clock, "pick", time_limit_s=0.8)
    events = [t.event for t in res.trace]
    assert events[2] == "hold:stale_frame" and events[4] == "hold:stale_frame"
    assert res.faults["stale_frame"] == 2
    assert pol.queries == len(events) - 2  # stale frames never reach the policy


def test_missing_frames_hold() -> None:
    clock, robot, _ = setup()
    cam = FakeCamera(clock, script={1: None, 2: "raise"})
    pol = GoalPolicy(robot)
    res = run_correction(robot, cam, pol, identity_pre, (0, 0), "pick", clock=clock, cfg=LOOP)
    assert res.outcome == "terminated"
    assert res.faults["missing_frame"] == 2
    assert [t.event for t in res.trace][1:3] == ["hold:missing_frame"] * 2


def test_camera_gone_ends_as_fault() -> None:
    clock, robot, _ = setup()
    cam = FakeCamera(clock, script=dict.fromkeys(range(100), "raise"))
    res = run_correction(robot, cam, GoalPolicy(robot), identity_pre, (0, 0), "pick", clock=clock)
    assert res.outcome == "fault" and res.faults["missing_frame"] == 10
    assert res.time_s == pytest.approx(1.0)  # ten ticks at 10 Hz, then give up
    assert robot.moves == []


def test_abort_between_ticks() -> None:
    clock, robot, _ = setup()
    abort = threading.Event()
    cam = FakeCamera(clock, hook=lambda i: abort.set() if i == 3 else None)
    pol = const_policy((1.0, 0.0))
    res = run_correction(
        robot, cam, pol, identity_pre, (0, 0), "pick", clock=clock, abort=abort, cfg=LOOP
    )
    # set during tick 3's capture: tick 3 commands nothing, the loop ends before tick 4
    assert res.outcome == "aborted" and res.updates == 3 and len(robot.moves) == 3
    assert robot.holds[-1] == clock.now()


def test_abort_before_start() -> None:
    clock, robot, cam = setup()
    abort = threading.Event()
    abort.set()
    res = run_correction(
        robot, cam, const_policy((1, 0)), identity_pre, (0, 0), "pick", clock=clock, abort=abort
    )
    assert res.outcome == "aborted" and res.updates == 0 and cam.reads == 0
    assert robot.holds


def test_exception_still_holds() -> None:
    clock, robot, cam = setup()

    def boom(i: int):
        if i == 2:
            raise RuntimeError("inference crashed")

    with pytest.raises(RuntimeError, match="inference crashed"):
        run_correction(
            robot, cam, GoalPolicy(robot, override=boom), identity_pre, (0, 0), "pick", clock=clock
        )
    assert robot.holds and robot.holds[-1] == clock.now()


def test_overruns_counted_and_deadlines_skipped() -> None:
    clock, robot, _ = setup()
    cam = FakeCamera(clock, hook=lambda i: clock.advance(0.25) if i == 1 else None)
    pol = const_policy((0.0, 0.0))
    res = correct(robot, cam, pol, clock, "pick", time_limit_s=1.0, max_frame_age_s=1.0)
    assert res.timing["overruns"] == 1
    starts = [t.t - 100.0 for t in res.trace]
    # ticks stay on the 0.1 s grid; the two deadlines the slow tick ran over are skipped
    assert starts[:3] == pytest.approx([0.0, 0.1, 0.4])
    assert all(abs(s * 10 - round(s * 10)) < 1e-6 for s in starts)


def test_shared_timer_accumulates() -> None:
    from deploy.core.timing import CycleTimer

    shared = CycleTimer()
    for _ in range(2):
        clock, robot, cam = setup()
        run_correction(
            robot,
            cam,
            const_policy((0, 0)),
            identity_pre,
            (0, 0),
            "pick",
            clock=clock,
            cfg=ServoConfig(time_limit_s=0.5),
            timer=shared,
        )
    assert shared.cycles == 10
    assert shared.summary()["update_hz_max"] > 0


@settings(max_examples=40, deadline=None)
@given(
    actions=st.lists(
        st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)), min_size=1, max_size=15
    ),
    normalize=st.booleans(),
    radius=st.floats(0.5, 8.0),
    max_step=st.floats(0.1, 3.0),
)
def test_property_commands_stay_inside_limits(actions, normalize, radius, max_step) -> None:
    clock, robot, cam = setup()
    pol = GoalPolicy(robot)
    pol.override = lambda i: vote(np.tile(actions[i % len(actions)], (4, 1)), np.zeros(4), 0.7, 3)
    cfg = ServoConfig(
        radius_mm=radius, max_step_mm=max_step, normalize_step=normalize, time_limit_s=1.0
    )
    run_correction(robot, cam, pol, identity_pre, (0, 0), "pick", clock=clock, cfg=cfg)
    for (_, pose, _), base in zip(robot.moves, robot.bases, strict=True):
        assert np.linalg.norm(pose.xy() - START.xy()) <= radius + 1e-6
        assert np.linalg.norm(pose.xy() - base.xy()) <= max_step + 1e-6


def test_clip_helpers() -> None:
    s, c = clip_step(np.array([3.0, 4.0]), 1.0)
    assert c and np.allclose(s, [0.6, 0.8])
    s, c = clip_step(np.array([0.3, 0.4]), 1.0)
    assert not c
    p, c = clip_to_disk(np.array([10.0, 0.0]), np.zeros(2), 2.0)
    assert c and np.allclose(p, [2.0, 0.0])


# --- startup checks and the shared preprocessing -------------------------------------------


class _SizedPolicy:
    input_size = (150, 150)
    lambda_mm = 1.0
    rate_hz = 10.0
    preprocess_config = {
        "crop_size": 150,
        "radius_px": 78.75,
        "red_hue_low": 15,
        "red_hue_high": 165,
        "red_sat_min": 90,
        "red_val_min": 20,
        "background": [0, 0, 0],
    }

    def query(self, crop, subtask):  # pragma: no cover - not queried here
        raise AssertionError


def test_preprocess_from_model_metadata_and_size_check() -> None:
    pytest.importorskip("cv2")
    pol = _SizedPolicy()
    servo = VisualServo(pol, clock=FakeClock())
    servo.check((600, 960, 3))  # the shared deploy.policy.preprocess makes 150x150 crops
    crop = servo.preprocess(np.zeros((600, 960, 3), np.uint8), np.array([480.0, 300.0]))
    assert crop.shape == (150, 150, 3) and crop.dtype == np.uint8
    small = preprocess_from_config({**pol.preprocess_config, "crop_size": 64})
    with pytest.raises(ValueError, match="disagree on preprocessing"):
        check_preprocess(pol, small, (600, 960, 3))
    with pytest.raises(ValueError, match="not valid here"):
        preprocess_from_config({"crop_size": 150, "colour": "red"})
    with pytest.raises(ValueError, match="RGB"):
        check_preprocess(pol, small, (600, 960))


def test_visual_servo_correct() -> None:
    clock, robot, cam = setup()
    servo = VisualServo(GoalPolicy(robot), preprocess=identity_pre, clock=clock)
    res = servo.correct(robot, cam, (1.0, 2.0), "pick")
    assert res.outcome == "terminated" and math.isfinite(res.time_s)


# --- confirmed termination ---------------------------------------------------------------


def test_a_single_vote_is_not_enough_when_confirmation_is_asked() -> None:
    # Queries 0-2 vote once each with a non-voting tick between; 5 and 6 vote in a row.
    votes = {0, 2, 5, 6}
    clock, robot, cam = setup()

    def script(i: int) -> EnsembleOutput:
        return vote(np.tile([1.0, 0.0], (4, 1)), np.full(4, 0.95 if i in votes else 0.05), 0.9, 3)

    pol = GoalPolicy(robot, override=script)
    res = correct(robot, cam, pol, clock, confirm_ticks=2, pace=1.0)
    assert res.outcome == "terminated" and pol.queries == 7
    events = [t.event for t in res.trace]
    assert events == ["confirm", "move", "confirm", "move", "move", "confirm", "terminate"]
    # the tool held still on each unconfirmed vote: no move was commanded on those ticks
    assert res.updates == 3 and len(robot.moves) == 3
    confirm_times = [t.t for t in res.trace if t.event == "confirm"]
    assert all(any(abs(h - c) < 1e-9 for h in robot.holds) for c in confirm_times)


def test_confirm_ticks_one_is_the_papers_first_vote_rule() -> None:
    clock, robot, cam = setup()
    pol = GoalPolicy(robot, override=lambda i: vote(np.zeros((4, 2)), np.full(4, 0.95), 0.9, 3))
    res = correct(robot, cam, pol, clock, confirm_ticks=1)
    assert res.outcome == "terminated" and pol.queries == 1 and res.updates == 0


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_confirm_ticks_must_be_a_positive_integer(bad) -> None:
    with pytest.raises(ValueError, match="confirm_ticks"):
        ServoConfig(confirm_ticks=bad)


def test_eval_confirm_ticks_flag_reaches_the_servo_config(capsys) -> None:
    import deploy.cli

    assert deploy.cli.main(["eval", "--confirm-ticks", "0", "--trials", "1"]) == 2
    assert "--confirm-ticks" in capsys.readouterr().err
    base = ["eval", "--policy", "ivs", "--model", __file__]
    a = deploy.cli.build_parser().parse_args([*base, "--confirm-ticks", "2"])
    assert deploy.cli._eval_config(a).extra["confirm_ticks"] == 2
    a = deploy.cli.build_parser().parse_args(base)
    assert "confirm_ticks" not in deploy.cli._eval_config(a).extra  # the servo's default


# --- settling: converged without a vote ----------------------------------------------------


def dither_policy(amplitude: float = 1.0) -> GoalPolicy:
    """Never votes; alternates +x / -x (a servo hovering about its goal)."""
    pol = GoalPolicy(None)  # type: ignore[arg-type]
    pol.override = lambda i: vote(
        np.tile([amplitude if i % 2 == 0 else -amplitude, 0.0], (4, 1)), np.zeros(4), 0.7, 3
    )
    return pol


def test_a_correction_dithering_in_place_ends_settled_and_completes() -> None:
    from deploy.policy.servo import OUTCOMES
    from deploy.trials.trial import COMPLETES_AFTER

    clock, robot, cam = setup()
    res = correct(robot, cam, dither_policy(), clock, "place", settle_s=1.0, settle_mm=1.0)
    assert res.outcome == "settled" and not res.terminated
    # the first tick at which a whole 1 s window of moves lies within 1 mm of its mean
    assert res.time_s == pytest.approx(1.0, abs=0.11)
    assert res.trace[-1].event == "settled" and robot.holds[-1] == clock.now()
    assert "settled" in OUTCOMES and "settled" in COMPLETES_AFTER
    # the same loop with settling off runs to the time limit
    clock, robot, cam = setup()
    res = correct(robot, cam, dither_policy(), clock, "place", settle_s=0, time_limit_s=2.0)
    assert res.outcome == "timeout" and res.time_s == pytest.approx(2.0)


def test_a_correction_still_travelling_does_not_settle() -> None:
    # Steady 1 mm steps at the default pace cover 4 mm/s: 8 mm in a 2 s window, whose ends lie
    # 4 mm from its mean, farther than settle_mm's 2.
    clock, robot, cam = setup()
    res = correct(
        robot, cam, const_policy((1.0, 0.0)), clock, "place", settle_s=2.0, time_limit_s=3.0
    )
    assert res.outcome == "timeout" and res.radius_clips == 0
    # ... until the radius pins it to the rim: then there is nowhere left to go.
    clock, robot, cam = setup()
    rim = {"settle_s": 2.0, "radius_mm": 3.0, "time_limit_s": 5.0}
    res = correct(robot, cam, const_policy((1.0, 0.0)), clock, "place", **rim)
    assert res.outcome == "settled" and res.radius_clips > 0
    assert res.time_s < 3.5  # on the rim after 0.75 s; a 2 s window within 2 mm soon after


def test_picks_do_not_settle_unless_asked() -> None:
    # A pick hovering far from its block may still find it; only places settle by default.
    clock, robot, cam = setup()
    res = correct(robot, cam, dither_policy(), clock, "pick", settle_s=1.0, time_limit_s=2.0)
    assert res.outcome == "timeout"
    clock, robot, cam = setup()
    res = correct(
        robot, cam, dither_policy(), clock, "pick", settle_s=1.0, settle_subtasks=("pick",)
    )
    assert res.outcome == "settled"
    with pytest.raises(ValueError, match="settle_subtasks"):
        ServoConfig(settle_subtasks="place")


def test_holding_is_not_settling() -> None:
    # A tool that holds (votes waiting for confirmation, stale frames) is not "moving in place":
    # the window needs at least half its ticks to be moves.
    clock, robot, cam = setup()
    pol = const_policy((0.0, 0.0))  # mean action below min_action_mm: commands nothing
    res = correct(robot, cam, pol, clock, "place", settle_s=1.0, time_limit_s=2.0)
    assert res.outcome == "timeout" and res.updates == 0


@pytest.mark.parametrize("field,bad", [("settle_s", -1.0), ("settle_mm", float("nan"))])
def test_settle_config_is_checked(field, bad) -> None:
    with pytest.raises(ValueError, match=field):
        ServoConfig(**{field: bad})
    with pytest.raises(ValueError, match="settle_mm"):
        ServoConfig(settle_s=1.0, settle_mm=0.0)
    assert ServoConfig(settle_s=0.0, settle_mm=0.0).settle_s == 0.0


def test_eval_settle_flag_reaches_the_servo_config(capsys) -> None:
    import deploy.cli

    assert deploy.cli.main(["eval", "--settle", "-1", "--trials", "1"]) == 2
    assert "--settle" in capsys.readouterr().err
    base = ["eval", "--policy", "ivs", "--model", __file__]
    a = deploy.cli.build_parser().parse_args([*base, "--settle", "0"])
    assert deploy.cli._eval_config(a).extra["settle_s"] == 0.0
