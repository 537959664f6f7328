"""The servo's input contract, tripped on purpose: frames of the wrong format, stale frames
(non-finite stamps, a frozen image re-stamped), non-finite targets, and a camera or policy
that blocks. Each ends the correction holding, with an outcome and a message; none sends a
command it should not."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from test_reapproach import RenderedCamera
from test_servo import START, GoalPolicy, PointRobot, const_policy, identity_pre
from timeboxed import within

from deploy.core.clock import FakeClock
from deploy.core.interfaces import Frame, Pose
from deploy.policy.onnx_policy import EnsembleOutput
from deploy.policy.servo import ServoConfig, VisualServo, check_preprocess, run_correction

SHAPE = (60, 80, 3)


class LiveCamera:
    """Fresh sensor noise in every frame, stamped now; ``bad(i)`` may replace frame i's image,
    ``stamp(i)`` its (seq, t), ``block`` (an Event) hangs the read from ``block_at`` on."""

    def __init__(self, clock: FakeClock, bad=None, stamp=None, block_at: int | None = None):
        self.clock, self.bad, self.stamp = clock, bad, stamp
        self.rng = np.random.default_rng(0)
        self.reads = 0
        self.block_at = block_at
        self.block, self.entered = threading.Event(), threading.Event()

    def read(self) -> Frame:
        i = self.reads
        self.reads += 1
        if self.block_at is not None and i >= self.block_at:
            self.entered.set()
            self.block.wait()  # a driver stuck in its capture call
        rgb = self.rng.integers(0, 256, SHAPE, dtype=np.uint8)
        if self.bad is not None:
            rgb = self.bad(i, rgb)
        seq, t = (i + 1, self.clock.now()) if self.stamp is None else self.stamp(i, self.clock)
        return Frame(rgb, t, seq)

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        return np.asarray(xy, float) * 7.5


def run(robot, cam, pol, clock, abort=None, **cfg):
    """``run_correction`` of the loop alone (no re-approach) on the identity preprocessing."""
    return run_correction(
        robot, cam, pol, identity_pre, (0, 0), "pick", clock=clock, abort=abort,
        cfg=ServoConfig(reapproach_mm=0.0, **cfg),
    )  # fmt: skip


def finite_moves(robot: PointRobot) -> bool:
    return all(math.isfinite(v) for _, p, _ in robot.moves for v in (p.x, p.y, p.roll))


# --- 2: the frame format is the contract -------------------------------------------------------

BAD_FORMATS = {
    "4x4": lambda rgb: rgb[:4, :4],
    "0x0": lambda rgb: rgb[:0, :0],
    "half resolution": lambda rgb: rgb[::2, ::2],
    "grey": lambda rgb: rgb[..., 0],
    "float": lambda rgb: rgb.astype(np.float32),
    "four channels": lambda rgb: np.concatenate([rgb, rgb[..., :1]], axis=2),
    "a list": lambda rgb: rgb.tolist(),
}


@pytest.mark.parametrize("name", list(BAD_FORMATS))
def test_a_camera_that_changes_format_ends_the_correction_as_a_fault_at_once(name) -> None:
    clock = FakeClock(100.0)
    robot = PointRobot(clock)
    cam = LiveCamera(clock, bad=lambda i, rgb: BAD_FORMATS[name](rgb) if i >= 3 else rgb)
    res = run(robot, cam, const_policy((1.0, 0.0)), clock)
    assert res.outcome == "fault"
    assert cam.reads == 4  # the first wrong frame ends it: no holding on, waiting for recovery
    assert len(robot.moves) == 3 and robot.holds[-1] == clock.now()
    assert res.faults["wrong_format"] == 1
    assert "format" in res.error and "(60, 80, 3)" in res.error  # names what was expected


def test_the_shape_checked_at_start_up_is_the_contract_from_the_first_frame() -> None:
    clock = FakeClock(100.0)
    robot = PointRobot(clock)
    servo = VisualServo(const_policy((1.0, 0.0)), preprocess=identity_pre, clock=clock)
    servo.check((120, 160, 3))  # what the camera gave at start-up
    cam = LiveCamera(clock)  # ... and what it gives now: (60, 80, 3)
    res = servo.correct(robot, cam, (0, 0), "place")
    assert res.outcome == "fault" and robot.moves == [] and cam.reads == 1
    assert "(60, 80, 3)" in res.error and "(120, 160, 3)" in res.error


@pytest.mark.parametrize("shape", [(0, 0, 3), (0, 80, 3), (60, 0, 3)])
def test_start_up_refuses_an_empty_frame_shape(shape) -> None:
    with pytest.raises(ValueError, match="empty"):
        check_preprocess(const_policy((0, 0)), identity_pre, shape)


# --- 4: stale frames ---------------------------------------------------------------------------

NAN, INF = float("nan"), float("inf")
BAD_STAMPS = {
    "NaN seq and t": lambda i, c: (NAN, NAN),
    "NaN t": lambda i, c: (i + 1, NAN),
    "NaN seq": lambda i, c: (NAN, c.now()),
    "inf seq": lambda i, c: (INF, c.now()),
    "-inf t": lambda i, c: (i + 1, -INF),
    "seq None": lambda i, c: (None, c.now()),
    "seq a string": lambda i, c: ("3", c.now()),
    "seq True": lambda i, c: (True, c.now()),
    "seq too large for a float": lambda i, c: (10**400, c.now()),
    "t from another clock, in the future": lambda i, c: (i + 1, c.now() + 3600.0),
}


@pytest.mark.parametrize("name", list(BAD_STAMPS))
def test_non_finite_stamps_are_stale(name) -> None:
    clock = FakeClock(100.0)
    robot = PointRobot(clock)
    pol = const_policy((1.0, 0.0))
    cam = LiveCamera(
        clock, stamp=lambda i, c: BAD_STAMPS[name](i, c) if i >= 2 else (i + 1, c.now())
    )
    res = run(robot, cam, pol, clock)
    assert res.outcome == "fault" and res.faults["stale_frame"] == 10
    assert pol.queries == 2 and len(robot.moves) == 2  # no query and no move on a stale frame
    assert "stale_frame" in res.error


def test_a_frozen_image_with_fresh_stamps_is_stale() -> None:
    clock = FakeClock(100.0)
    robot = PointRobot(clock)
    frozen: dict = {}

    def freeze(i: int, rgb: np.ndarray) -> np.ndarray:
        if i == 2:
            frozen["rgb"] = rgb
        return frozen["rgb"].copy() if i > 2 else rgb  # the same bytes in a new array

    pol = const_policy((1.0, 0.0))
    res = run(robot, LiveCamera(clock, bad=freeze), pol, clock)
    assert res.outcome == "fault" and res.faults["stale_frame"] == 10
    assert pol.queries == 3 and len(robot.moves) == 3
    events = [t.event for t in res.trace]
    assert events == ["move"] * 3 + ["hold:stale_frame"] * 10


def test_a_camera_reusing_its_buffer_is_not_mistaken_for_a_frozen_one() -> None:
    clock = FakeClock(100.0)
    robot = PointRobot(clock)
    buf = np.zeros(SHAPE, np.uint8)

    def in_place(i: int, rgb: np.ndarray) -> np.ndarray:
        buf[...] = rgb  # a driver that writes each new frame into one buffer
        return buf

    res = run(robot, LiveCamera(clock, bad=in_place), GoalPolicy(robot), clock)
    assert res.outcome == "terminated" and res.faults["stale_frame"] == 0


def test_a_noise_free_source_may_turn_the_identical_image_rule_off() -> None:
    clock = FakeClock(100.0)
    robot = PointRobot(clock)
    still = np.zeros(SHAPE, np.uint8)
    cam = LiveCamera(clock, bad=lambda i, rgb: still)
    res = run(robot, cam, GoalPolicy(robot), clock, identical_frames_stale=False)
    assert res.outcome == "terminated" and res.faults["stale_frame"] == 0
    robot = PointRobot(clock)  # the same still image under the default rule: stale
    res = run(robot, LiveCamera(clock, bad=lambda i, rgb: still), GoalPolicy(robot), clock)
    assert res.outcome == "fault" and res.faults["stale_frame"] == 10


class RestampedCamera(RenderedCamera):
    """The renderer's frames (the tool drawn where it is), re-stamped by ``stamp(i, frame)``."""

    def __init__(self, clock, robot, stamp) -> None:
        super().__init__(clock, robot)
        self.stamp = stamp

    def read(self) -> Frame:
        return self.stamp(self.reads, super().read())


def reapproach(cam_factory, offset=(9.0, -5.0)):
    clock = FakeClock(100.0)
    robot = PointRobot(clock, offset=offset)
    cam = cam_factory(clock, robot)
    res = run_correction(
        robot, cam, GoalPolicy(robot), identity_pre, (0, 0), "pick", clock=clock,
        cfg=ServoConfig(),
    )  # fmt: skip
    return res, robot


def test_the_reapproach_does_not_shift_again_on_a_frozen_image() -> None:
    first: dict = {}

    def freeze(i: int, f: Frame) -> Frame:  # the first look's image, re-stamped fresh after it
        first.setdefault("rgb", f.rgb)
        return Frame(first["rgb"].copy(), f.t, f.seq)

    res, robot = reapproach(lambda c, r: RestampedCamera(c, r, freeze))
    assert res.reapproach_moves == 1  # one shift from the first look; the frozen second is stale
    assert np.linalg.norm(robot.moves[0][1].xy() - START.xy()) < 8.0
    assert res.outcome == "fault" and res.faults["stale_frame"] == 10  # the loop sees it too


def test_the_reapproach_never_shifts_on_a_frame_with_non_finite_stamps() -> None:
    res, robot = reapproach(
        lambda c, r: RestampedCamera(c, r, lambda i, f: Frame(f.rgb, NAN, f.seq))
    )
    assert res.reapproach_moves == 0 and robot.moves == []
    assert res.outcome == "fault" and res.faults["stale_frame"] == 10


# --- 5: non-finite targets ---------------------------------------------------------------------


def lying(action) -> EnsembleOutput:
    """An output that says it is valid but carries a non-finite mean action."""
    a = np.asarray(action, float)
    return EnsembleOutput(np.tile(a, (4, 1)), np.zeros(4), a, False, 0, True)


@pytest.mark.parametrize("action", [(NAN, 0.0), (INF, 1.0), (-INF, -INF), (NAN, NAN)])
@pytest.mark.parametrize("normalize", [True, False])
def test_a_non_finite_action_is_a_fault_at_once_and_never_sent(action, normalize) -> None:
    clock = FakeClock(100.0)
    robot = PointRobot(clock)
    pol = GoalPolicy(robot, override=lambda i: lying(action) if i == 2 else None)
    res = run(robot, LiveCamera(clock), pol, clock, normalize_step=normalize)
    assert res.outcome == "fault" and pol.queries == 3
    assert len(robot.moves) == 2 and finite_moves(robot)
    assert res.faults["non_finite"] == 1 and "not a finite" in res.error


class DriftingRobot(PointRobot):
    """A setpoint readback that turns non-finite after ``after`` moves (a broken readback)."""

    def __init__(self, clock, after: int, value: float = NAN) -> None:
        super().__init__(clock)
        self.after, self.value = after, value

    def commanded_pose(self) -> Pose:
        p = super().commanded_pose()
        return Pose(self.value, p.y, p.roll) if len(self.moves) >= self.after else p


@pytest.mark.parametrize("value", [NAN, INF])
def test_a_non_finite_commanded_pose_is_a_fault_at_once(value) -> None:
    clock = FakeClock(100.0)
    robot = DriftingRobot(clock, after=2, value=value)
    res = run(robot, LiveCamera(clock), const_policy((1.0, 0.0)), clock)
    assert res.outcome == "fault" and len(robot.moves) == 2 and finite_moves(robot)
    assert "commanded pose" in res.error


def test_a_non_finite_start_pose_moves_nothing_even_with_the_reapproach_on() -> None:
    clock = FakeClock(100.0)
    robot = DriftingRobot(clock, after=0)
    res = run_correction(
        robot, LiveCamera(clock), const_policy((1.0, 0.0)), identity_pre, (0, 0), "pick",
        clock=clock, cfg=ServoConfig(reapproach_mm=1.0),
    )  # fmt: skip
    assert res.outcome == "fault" and robot.moves == [] and robot.holds
    assert "commanded pose" in res.error


# Members' actions this large are finite, but the ensemble's vote averages the last two into an
# infinite mean it still calls valid: clipped to a finite step, or refused at once.
@pytest.mark.parametrize(
    "action,outcome",
    [((1e300, 1e300), "timeout"), ((1e308, -1e308), "fault"), ((-1e-300, 5e307), "fault")],
)
@pytest.mark.parametrize("normalize", [True, False])
def test_huge_actions_are_clipped_or_refused_never_sent_raw(action, outcome, normalize) -> None:
    clock = FakeClock(100.0)
    robot = PointRobot(clock)
    res = run(robot, LiveCamera(clock), const_policy(action), clock, time_limit_s=0.5,
              normalize_step=normalize)  # fmt: skip
    assert res.outcome == outcome and finite_moves(robot)
    assert len(robot.moves) == (5 if outcome == "timeout" else 0)
    for (_, pose, _), base in zip(robot.moves, robot.bases, strict=True):
        assert np.linalg.norm(pose.xy() - base.xy()) <= ServoConfig().max_step_mm + 1e-9
        assert np.linalg.norm(pose.xy() - START.xy()) <= ServoConfig().radius_mm + 1e-9


# --- 6: a camera or a policy that blocks -------------------------------------------------------


class BlockingPolicy(GoalPolicy):
    """Hangs in ``query`` from query ``at`` on (an inference runtime that deadlocked)."""

    def __init__(self, robot, at: int) -> None:
        super().__init__(robot)
        self.at, self.block, self.entered = at, threading.Event(), threading.Event()

    def query(self, crop, subtask):
        if self.queries >= self.at:
            self.entered.set()
            self.block.wait()
        return super().query(crop, subtask)


def in_thread(fn, limit_s: float = 5.0):
    """``fn()`` on a thread of its own, and the wall time it took; fails past ``limit_s``."""
    t0 = time.monotonic()
    res = within(fn, limit_s, what="the correction")
    return res, time.monotonic() - t0


def blocked_at(what: str, at: int) -> tuple[FakeClock, PointRobot, LiveCamera, BlockingPolicy]:
    """A loop whose camera read (``what`` = "read") or policy query ("query") hangs from call
    ``at`` on; release both ``block`` events when done."""
    clock = FakeClock(100.0)
    robot = PointRobot(clock)
    cam = LiveCamera(clock, block_at=at if what == "read" else None)
    return clock, robot, cam, BlockingPolicy(robot, at=at if what == "query" else 10**9)


@pytest.mark.parametrize("what", ["read", "query"])
def test_a_blocked_call_is_a_fault_by_its_deadline(what) -> None:
    clock, robot, cam, pol = blocked_at(what, 3)
    deadlines = {"read_timeout_s": 0.2, "query_timeout_s": 0.2}
    try:
        res, wall = in_thread(lambda: run(robot, cam, pol, clock, **deadlines))
    finally:
        cam.block.set()
        pol.block.set()
    assert res.outcome == "fault" and wall < 2.0
    assert len(robot.moves) == 3 and robot.holds[-1] == clock.now()
    assert res.faults["blocked"] == 1
    assert ("camera read" if what == "read" else "policy query") in res.error
    assert "0.20 s" in res.error and "abandoned" in res.error


@pytest.mark.parametrize("what", ["read", "query"])
def test_abort_is_honoured_within_a_tick_while_a_call_is_blocked(what) -> None:
    clock, robot, cam, pol = blocked_at(what, 2)
    abort = threading.Event()
    stamp: dict = {}
    holds: list[float] = []
    hold = robot.hold
    robot.hold = lambda: (holds.append(time.monotonic()), hold())[1]  # when the arm held (wall)

    def press() -> None:  # an operator's /abort, from the daemon's HTTP thread, mid-call
        (cam if what == "read" else pol).entered.wait(5.0)
        time.sleep(0.05)
        stamp["t"] = time.monotonic()
        abort.set()

    threading.Thread(target=press, daemon=True).start()
    try:
        res, _ = in_thread(lambda: run(robot, cam, pol, clock, abort=abort))
        latency = min(t for t in holds if t >= stamp["t"]) - stamp["t"]
    finally:
        cam.block.set()
        pol.block.set()
    assert res.outcome == "aborted" and latency < 0.1  # within one 10 Hz tick
    assert len(robot.moves) == 2 and robot.holds
    assert "abort" in (res.error or "")


def test_deadline_defaults_scale_with_the_tick_and_are_checked() -> None:
    cfg = ServoConfig().resolve(const_policy((0, 0)))
    assert cfg.read_timeout_s == pytest.approx(0.3) and cfg.query_timeout_s == 0.5
    assert ServoConfig(rate_hz=20.0).resolve(None).read_timeout_s == pytest.approx(0.15)
    for bad in (0.0, -1.0, NAN, INF):
        with pytest.raises(ValueError, match="read_timeout_s"):
            ServoConfig(read_timeout_s=bad)
        with pytest.raises(ValueError, match="query_timeout_s"):
            ServoConfig(query_timeout_s=bad)
