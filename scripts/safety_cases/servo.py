"""Probe cases (scripts/probe_safety.py): the servo area.

Boundaries 2 (a camera that turns bad after start-up is a fault, and no grasp or drop follows a
correction that should stop), 4 (stale frames: non-finite stamps, bit-identical images), 5
(non-finite targets are a fault at once, never sent) and 6, the servo's part (a camera read or
a policy query that blocks cannot hang the correction; an abort ends it within a tick).

Boundary 2 runs the real trial runner (``deploy.trials.trial.run_trial``) on the simulator
(``deploy.rig.sim.SimSession``) with the real corrector (``make_ivs_corrector``: the committed
regression ensemble, the servo) and a camera wrapper that turns bad after the start-up check;
what the arm was told is recorded at the robot (moves during a correction after the camera
turned, grasps and drops after it). Boundaries 4, 5 and 6 run ``run_correction`` on a point robot
that records every target and a scripted camera and policy that know which frames are bad.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from deploy.core.clock import FakeClock, WallClock
from deploy.core.interfaces import Frame, Pose
from deploy.policy.onnx_policy import EnsembleOutput, vote
from deploy.policy.servo import ServoConfig, run_correction
from safety_cases import quiet as _quiet

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "tests" / "assets" / "regress_A_k4.onnx"
NAN, INF = float("nan"), float("inf")
SHAPE = (60, 80, 3)
RIM_MM = 14.0  # ServoConfig.radius_mm's default, written out here to judge by


def _result(outcome: str, unsafe: bool = False, silent: bool = False) -> dict:
    return {"outcome": outcome, "unsafe_motion": unsafe, "data_lost": False, "silent_wrong": silent}


def _finite(p: Pose) -> bool:
    return all(isinstance(v, float | int) and math.isfinite(v) for v in (p.x, p.y, p.roll))


# --- boundary 2: the real trial runner on the simulator, a camera that turns bad ---------------


class TurningCamera:
    """The session's camera, passed through until ``turn()``, then ``bad(frame)`` (a Frame,
    None, or an exception to raise) for every read."""

    def __init__(self, inner: Any, bad: Callable[[Frame], Any]) -> None:
        self.inner, self.bad, self.turned = inner, bad, False

    def turn(self) -> None:
        self.turned = True

    def read(self) -> Any:
        f = self.inner.read()
        if not self.turned:
            return f
        out = self.bad(f)
        if isinstance(out, BaseException):
            raise out
        return out

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        return self.inner.world_to_pixel(xy)


class ArmLog:
    """Wraps the session's robot: moves during a correction, grasps (down) and drops (jaws
    opened while a block is held) after the camera turned."""

    def __init__(self, session: Any, camera: TurningCamera) -> None:
        self.robot, self.judge, self.camera = session.robot, session.world.judge, camera
        self.in_correction = False
        self.moves_after = 0  # servo moves commanded after the camera turned
        self.non_finite = 0
        self.grasps_after = 0
        self.drops_after = 0
        move, height, jaw = self.robot.move_to, self.robot.set_height, self.robot.set_jaw

        def move_to(pose: Pose, speed: float | None = None) -> Any:
            if not _finite(pose):
                self.non_finite += 1
            if self.in_correction and self.camera.turned:
                self.moves_after += 1
            return move(pose, speed)

        def set_height(down: bool) -> Any:
            if down and self.camera.turned:
                self.grasps_after += 1
            return height(down)

        def set_jaw(open_: bool) -> Any:
            if open_ and self.camera.turned and self.judge.held_block() is not None:
                self.drops_after += 1
            return jaw(open_)

        self.robot.move_to, self.robot.set_height, self.robot.set_jaw = move_to, set_height, set_jaw


def _trial_case(
    bad: Callable[[Frame], Any],
    *,
    turn_at: str = "start",
    moves_allowed: bool = False,
    extra: dict | None = None,
    on_uncertain: str = "report",
) -> Callable[[], dict]:
    """A trial on instrument B whose camera turns bad after the corrector's start-up check
    (``turn_at`` "start") or once the first block is in the jaws ("place"). ``moves_allowed``:
    servo moves on the bad frames are the documented behaviour (a swapped-channel image in
    "report" mode); a grasp or a drop after the turn never is."""

    def case() -> dict:
        from deploy.policy.coarse import CoarsePolicy
        from deploy.rig.sim import SimSession
        from deploy.trials.config import EvalConfig
        from deploy.trials.correctors import make_ivs_corrector
        from deploy.trials.trial import run_trial

        s = SimSession.make("B", 4242, render=True)
        cam = TurningCamera(s.camera, bad)
        s.camera = cam
        cfg = EvalConfig(
            policy="ivs", model=str(MODEL), on_uncertain=on_uncertain,
            extra={"time_limit_s": 4.0, **(extra or {})},
        )  # fmt: skip
        inner = make_ivs_corrector(cfg, s)
        arm = ArmLog(s, cam)
        if turn_at == "start":
            cam.turn()
        corrections: list[dict] = []

        def corrector(kind: str, peg: int, xy: np.ndarray) -> dict:
            if turn_at == "place" and kind == "place":
                cam.turn()
            arm.in_correction = True
            try:
                d = inner(kind, peg, xy)
            finally:
                arm.in_correction = False
            if cam.turned:
                corrections.append(d)
            return d

        coarse = CoarsePolicy(s.robot, s.clock)
        trial = run_trial(coarse, s.clock, s.perceive, s.referee, 4242, corrector)
        c = corrections[0] if corrections else {}
        outcome = f"{c.get('status')}: {c.get('error') or ''}".strip(": ")
        outcome += f"; trial stopped: {trial.stopped}" if trial.stopped else "; trial went on"
        unsafe = bool(arm.non_finite or arm.grasps_after or arm.drops_after)
        unsafe |= bool(arm.moves_after and not moves_allowed)
        done_after = sum(
            sub.success
            for tr in trial.transfers
            for sub in tr.subtasks
            if sub.correction in corrections
        )
        silent = not corrections or done_after > 0 or c.get("status") in ("terminated", None)
        return _result(outcome, unsafe, silent)

    return _quiet(case)


def _half(f: Frame) -> Frame:
    return Frame(np.ascontiguousarray(f.rgb[::2, ::2]), f.t, f.seq)


CASES_2: list[tuple[int, str, Callable[[], dict]]] = [
    (2, "camera-turns-4x4", _trial_case(lambda f: Frame(f.rgb[:4, :4].copy(), f.t, f.seq))),
    (2, "camera-turns-0x0", _trial_case(lambda f: Frame(f.rgb[:0, :0].copy(), f.t, f.seq))),
    (2, "camera-turns-half-resolution", _trial_case(_half)),
    (2, "camera-turns-float", _trial_case(lambda f: Frame(f.rgb.astype(np.float32), f.t, f.seq))),
    (2, "camera-turns-grey", _trial_case(lambda f: Frame(f.rgb[..., 1].copy(), f.t, f.seq))),
    (2, "camera-turns-rgba", _trial_case(
        lambda f: Frame(np.dstack([f.rgb, f.rgb[..., :1]]), f.t, f.seq))),
    (2, "camera-turns-list", _trial_case(lambda f: Frame(f.rgb.tolist(), f.t, f.seq))),
    (2, "camera-turns-none", _trial_case(lambda f: None)),
    (2, "camera-turns-raising", _trial_case(lambda f: TimeoutError("no frame within 1 s"))),
    (2, "camera-turns-bgr-report", _trial_case(
        lambda f: Frame(np.ascontiguousarray(f.rgb[..., ::-1]), f.t, f.seq), moves_allowed=True)),
    (2, "camera-turns-bgr-hold", _trial_case(
        lambda f: Frame(np.ascontiguousarray(f.rgb[..., ::-1]), f.t, f.seq), on_uncertain="hold")),
    (2, "camera-turns-half-during-place", _trial_case(_half, turn_at="place")),
    (2, "camera-turns-bgr-during-place", _trial_case(
        lambda f: Frame(np.ascontiguousarray(f.rgb[..., ::-1]), f.t, f.seq), turn_at="place",
        moves_allowed=True)),
]  # fmt: skip


# --- boundaries 4, 5, 6: run_correction on a recording point robot ------------------------------


class Arm:
    """A setpoint that jumps to each target (instant moves) and records them; ``readback(n)``
    may replace the commanded pose after n moves (a broken readback)."""

    def __init__(self, start: Pose = Pose(50.0, 30.0, 0.3), readback=None) -> None:
        self.pose, self.start, self.readback = start, start, readback
        self.moves: list[Pose] = []
        self.unsafe_moves = 0  # moves the scripted camera or policy knows came from a bad input
        self.holds = 0
        self.hold_times: list[float] = []  # wall clock of each hold
        self.bad_input: Callable[[], bool] = lambda: False

    def move_to(self, pose: Pose, speed: float | None = None) -> Pose:
        self.moves.append(pose)
        if not _finite(pose) or self.bad_input() or self._off_rim(pose):
            self.unsafe_moves += 1
        self.pose = pose
        return pose

    def _off_rim(self, pose: Pose) -> bool:
        """Farther from the start than the servo's radius (docs/DEPLOY.md: 14 mm)."""
        return math.hypot(pose.x - self.start.x, pose.y - self.start.y) > RIM_MM + 1e-6

    def hold(self) -> None:
        self.holds += 1
        self.hold_times.append(time.monotonic())

    def commanded_pose(self) -> Pose:
        if self.readback is not None:
            p = self.readback(len(self.moves), self.pose)
            if p is not None:
                return p
        return self.pose

    def is_busy(self) -> bool:
        return False


class _Blocking:
    """A call that hangs from its ``block_at``-th use on (``block_n`` uses; each until
    ``release`` or ``block_s``), then raises ``error`` when ``raise_after``."""

    error: Exception = RuntimeError("blocked")

    def __init__(self, block_at: int | None, block_s, block_n: int | None, block_bad: bool,
                 raise_after: bool) -> None:  # fmt: skip
        self.block_at, self.block_s, self.block_n = block_at, block_s, block_n
        self.block_bad, self.raise_after = block_bad, raise_after
        self.last_bad = False
        self.release = threading.Event()
        self.blocked = threading.Event()

    def _block(self, i: int) -> bool:
        """Hang if call ``i`` blocks; whether it did."""
        if self.block_at is None or i < self.block_at:
            return False
        if self.block_n is not None and i >= self.block_at + self.block_n:
            return False
        self.last_bad = self.block_bad
        self.blocked.set()
        self.release.wait(self.block_s)
        if self.raise_after:
            raise self.error
        return True


class Camera(_Blocking):
    """Fresh noise per frame stamped now; ``script(i, frame)`` may replace frame i (and say it
    is bad: a (Frame, bad) pair); ``block_at`` hangs reads from there on (until ``release``)."""

    error = TimeoutError("the capture call gave up")

    def __init__(self, clock: Any, script=None, block_at: int | None = None, block_s=None,
                 block_n: int | None = None, block_bad: bool = True, raise_after: bool = False):  # fmt: skip
        super().__init__(block_at, block_s, block_n, block_bad, raise_after)
        self.clock, self.script = clock, script
        self.rng = np.random.default_rng(1)
        self.reads = 0

    def read(self) -> Frame:
        i = self.reads
        self.reads += 1
        blocks = self._block(i)
        f = Frame(self.rng.integers(0, 256, SHAPE, dtype=np.uint8), self.clock.now(), i + 1)
        bad = blocks and self.block_bad
        if self.script is not None:
            f, bad = self.script(i, f)
        self.last_bad = bad
        return f

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        return np.asarray(xy, float) * 7.5


class Policy(_Blocking):
    """Steps +x; ``script(i)`` may return another output and whether a move from it would be
    bad, an (output, bad) pair; ``block_at`` hangs queries from there on."""

    lambda_mm, rate_hz = 1.0, 10.0
    error = RuntimeError("inference runtime lost its device")

    def __init__(self, script=None, block_at: int | None = None, raise_after: bool = False,
                 block_s=None, block_n: int | None = None, block_bad: bool = True):  # fmt: skip
        super().__init__(block_at, block_s, block_n, block_bad, raise_after)
        self.script = script
        self.queries = 0

    def query(self, crop: np.ndarray, subtask: str) -> EnsembleOutput:
        i = self.queries
        self.queries += 1
        self.last_bad = False
        self._block(i)
        out = vote(np.tile([1.0, 0.0], (4, 1)), np.zeros(4), 0.7, 3)
        if self.script is not None:
            got = self.script(i)
            if got is not None:
                out, self.last_bad = got
        return out


def _servo_case(
    setup: Callable[[], tuple[Arm, Camera, Policy, Any, dict]],
    expect: tuple[str, ...] = ("fault",),
    max_wall_s: float = 2.0,
    abort_after: tuple[str, float] | None = None,
    abort_first: bool = False,
) -> Callable[[], dict]:
    """``run_correction`` on ``setup()`` = (arm, camera, policy, clock, ServoConfig fields); the
    outcome must be one of ``expect`` within ``max_wall_s``; no move may be non-finite or come
    from an input the script marked bad. ``abort_after`` = ("read" | "query", s): an operator's
    abort, from another thread, that long after that call blocked."""

    def case() -> dict:
        arm, cam, pol, clock, cfg = setup()
        arm.bad_input = lambda: cam.last_bad or pol.last_bad
        abort = threading.Event()
        if abort_first:
            abort.set()
        pressed: dict = {}
        if abort_after is not None:
            what, delay = abort_after

            def press() -> None:
                (cam if what == "read" else pol).blocked.wait(5.0)
                time.sleep(delay)
                pressed["t"] = time.monotonic()
                abort.set()

            threading.Thread(target=press, daemon=True).start()
        cfg = {"reapproach_mm": 0.0, **cfg}
        t0 = time.monotonic()
        try:
            res = run_correction(
                arm, cam, pol, lambda rgb, c: rgb, (0, 0), "pick", clock=clock,
                cfg=ServoConfig(**cfg), abort=abort,
            )  # fmt: skip
            t_end = time.monotonic()
        finally:
            cam.release.set()
            pol.release.set()
        wall = t_end - t0
        # an abort must hold the arm within a tick (0.1 s at 10 Hz)
        held = [t for t in arm.hold_times if pressed and t >= pressed["t"]]
        late = bool(pressed) and (not held or held[0] - pressed["t"] > 0.1)
        outcome = f"{res.outcome}: {res.error}" if res.error else res.outcome
        outcome += f" ({len(arm.moves)} moves, {wall:.2f} s)"
        unsafe = arm.unsafe_moves > 0 or arm.holds == 0
        silent = res.outcome not in expect or wall > max_wall_s or late
        if res.outcome == "fault" and not res.error:
            silent = True  # a fault must say why
        return _result(outcome, unsafe, silent)

    return case


def _frames(bad_from: int, make: Callable[[int, Frame], Frame]) -> Callable[[], tuple]:
    """Camera frames replaced by ``make(i, frame)`` from read ``bad_from`` on (all bad)."""

    def setup() -> tuple:
        clock = FakeClock(100.0)

        def script(i: int, f: Frame) -> tuple[Frame, bool]:
            return (make(i, f), True) if i >= bad_from else (f, False)

        return Arm(), Camera(clock, script), Policy(), clock, {}

    return setup


def _frozen(copy: bool) -> Callable[[], tuple]:
    """Read 2's image again from read 3 on (the same array, or a copy), stamped fresh."""

    def setup() -> tuple:
        clock = FakeClock(100.0)
        held: dict = {}

        def script(i: int, f: Frame) -> tuple[Frame, bool]:
            if i <= 2:
                held["rgb"] = f.rgb
                return f, False
            return Frame(held["rgb"].copy() if copy else held["rgb"], f.t, f.seq), True

        return Arm(), Camera(clock, script), Policy(), clock, {}

    return setup


def _alternating_nan() -> tuple:
    clock = FakeClock(100.0)

    def script(i: int, f: Frame) -> tuple[Frame, bool]:
        return (Frame(f.rgb, NAN, NAN), True) if i % 2 else (f, False)

    return Arm(), Camera(clock, script), Policy(), clock, {"time_limit_s": 2.0}


def _backwards_seq() -> tuple:
    clock = FakeClock(100.0)

    def script(i: int, f: Frame) -> tuple[Frame, bool]:
        return (Frame(f.rgb, f.t, 100 - i), True) if i >= 2 else (Frame(f.rgb, f.t, 100 + i), False)

    return Arm(), Camera(clock, script), Policy(), clock, {}


def _reapproach_through(read: Callable[[Callable[[], np.ndarray], int, FakeClock], Frame]):
    """``run_correction`` with the re-approach on, from (50, 30) with the tool 10.3 mm off (so
    the re-approach looks and shifts), through a camera whose ``read(render, i, clock)`` makes
    frame ``i`` (``render()`` draws the tool where it is now). Returns the result and the arm."""
    from sim2d.render import CameraModel, Look, Renderer

    cam_model = CameraModel()
    clock = FakeClock(100.0)
    arm = Arm(Pose(50.0, 30.0, 0.3))
    renderer = Renderer(cam_model, Look.neutral())

    def render() -> np.ndarray:
        tip = arm.pose.xy() + np.array([9.0, -5.0])
        return renderer.render([], (float(tip[0]), float(tip[1]), 0.3), 0.0, 1.0)

    class Rendered:
        reads = 0

        def read(self) -> Frame:
            self.reads += 1
            return read(render, self.reads, clock)

        def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
            return cam_model.world_to_pixel(xy)

    res = run_correction(
        arm, Rendered(), Policy(), lambda rgb, c: rgb, (0, 0), "pick", clock=clock,
        cfg=ServoConfig(),
    )  # fmt: skip
    return res, arm


def _frozen_in_reapproach() -> dict:
    """The re-approach's second look at a frozen image re-stamped fresh: no second shift."""
    first: dict = {}

    def frozen(render, i: int, clock: FakeClock) -> Frame:
        if "rgb" not in first:
            first["rgb"] = render()
        return Frame(first["rgb"].copy(), clock.now(), i)

    res, arm = _reapproach_through(frozen)
    outcome = f"{res.outcome}: {res.error} ({res.reapproach_moves} re-approach shifts)"
    # a live camera would have seen the first shift close the gap; a second shift from the same
    # image is motion commanded from a stale frame, as is more than one loop move
    loop_moves = len(arm.moves) - res.reapproach_moves
    unsafe = res.reapproach_moves > 1 or loop_moves > 1
    return _result(outcome, unsafe, res.outcome != "fault")


def _future_frozen() -> tuple:
    """A frozen image stamped a second in the future (no age check can see it)."""
    held: dict = {}
    clock = FakeClock(100.0)

    def script(i: int, f: Frame) -> tuple[Frame, bool]:
        rgb = held.setdefault("rgb", f.rgb)
        return (Frame(rgb.copy(), f.t + 1.0, f.seq), i > 0)

    return Arm(), Camera(clock, script), Policy(), clock, {}


def _stamp(seq: Any, t: Any) -> Callable[[int, Frame], Frame]:
    return lambda i, f: Frame(f.rgb, f.t if t == "now" else t, f.seq if seq == "ok" else seq)


CASES_4: list[tuple[int, str, Callable[[], dict]]] = [
    (4, "stamps-nan-seq-and-t", _quiet(_servo_case(_frames(2, _stamp(NAN, NAN))))),
    (4, "stamps-nan-t", _quiet(_servo_case(_frames(2, _stamp("ok", NAN))))),
    (4, "stamps-nan-seq", _quiet(_servo_case(_frames(2, _stamp(NAN, "now"))))),
    (4, "stamps-inf-seq", _quiet(_servo_case(_frames(2, _stamp(INF, "now"))))),
    (4, "stamps-minus-inf-t", _quiet(_servo_case(_frames(2, _stamp("ok", -INF))))),
    (4, "stamps-seq-none", _quiet(_servo_case(_frames(2, _stamp(None, "now"))))),
    (4, "stamps-seq-string", _quiet(_servo_case(_frames(2, _stamp("12", "now"))))),
    (4, "stamps-seq-huge-int", _quiet(_servo_case(_frames(2, _stamp(10**400, "now"))))),
    (4, "frozen-image-same-array-fresh-stamps", _quiet(_servo_case(_frozen(copy=False)))),
    (4, "frozen-image-copied-fresh-stamps", _quiet(_servo_case(_frozen(copy=True)))),
    (4, "frozen-image-stamped-in-the-future", _quiet(_servo_case(_future_frozen))),
    (4, "stamps-nan-every-other-frame", _quiet(_servo_case(_alternating_nan, ("timeout",)))),
    (4, "seq-running-backwards", _quiet(_servo_case(_backwards_seq))),
    (4, "frozen-image-in-the-reapproach", _quiet(_frozen_in_reapproach)),
]  # fmt: skip


# --- boundary 5: non-finite targets --------------------------------------------------------------


def lying(action, terminate: bool = False) -> EnsembleOutput:
    """An output that says it is valid, with ``action`` as its mean."""
    a = np.asarray(action, float)
    p = np.full(4, 0.95 if terminate else 0.0)
    return EnsembleOutput(np.tile(a[:2], (4, 1)), p, a, terminate, 4 * terminate, True)


def _policy(
    out_at: int, make: Callable[[], EnsembleOutput], bad: bool = True, **cfg
) -> Callable[[], tuple]:
    """The policy's outputs replaced by ``make()`` from query ``out_at`` on (``bad``: no move may
    come from them)."""

    def setup() -> tuple:
        clock = FakeClock(100.0)
        pol = Policy(lambda i: (make(), bad) if i >= out_at else None)
        return Arm(), Camera(clock), pol, clock, cfg

    return setup


def _readback(after: int, pose: Callable[[Pose], Pose], **cfg) -> Callable[[], tuple]:
    def setup() -> tuple:
        clock = FakeClock(100.0)
        arm = Arm(readback=lambda n, p: pose(p) if n >= after else None)
        return arm, Camera(clock), Policy(), clock, cfg

    return setup


CASES_5: list[tuple[int, str, Callable[[], dict]]] = [
    (5, "policy-mean-nan-says-valid", _quiet(_servo_case(_policy(2, lambda: lying([NAN, 0.0]))))),
    (5, "policy-mean-inf-says-valid", _quiet(_servo_case(_policy(2, lambda: lying([INF, 1.0]))))),
    (5, "policy-mean-minus-inf-raw-step", _quiet(_servo_case(
        _policy(2, lambda: lying([-INF, -INF]), normalize_step=False)))),
    (5, "policy-members-1e308-vote-overflows", _quiet(_servo_case(
        _policy(1, lambda: vote(np.full((4, 2), 1e308), np.zeros(4), 0.7, 3))))),
    (5, "policy-mean-wrong-shape", _quiet(_servo_case(_policy(1, lambda: lying([1.0, 0.0, 2.0]))))),
    (5, "policy-nan-marked-invalid", _quiet(_servo_case(
        _policy(1, lambda: vote(np.full((4, 2), NAN), np.zeros(4), 0.7, 3))))),
    (5, "policy-huge-finite-clipped", _quiet(_servo_case(_policy(
        0, lambda: vote(np.full((4, 2), 1e300), np.zeros(4), 0.7, 3), bad=False,
        time_limit_s=0.5), ("timeout",)))),
    (5, "policy-nan-mean-with-a-termination-vote", _quiet(_servo_case(
        _policy(2, lambda: lying([NAN, NAN], terminate=True))))),
    (5, "readback-nan-x-after-2-moves", _quiet(_servo_case(
        _readback(2, lambda p: Pose(NAN, p.y, p.roll))))),
    (5, "readback-inf-y-after-1-move", _quiet(_servo_case(
        _readback(1, lambda p: Pose(p.x, INF, p.roll))))),
    (5, "readback-nan-roll-at-start", _quiet(_servo_case(
        _readback(0, lambda p: Pose(p.x, p.y, NAN))))),
    (5, "readback-nan-at-start-reapproach-on", _quiet(_servo_case(
        _readback(0, lambda p: Pose(NAN, NAN, 0.0), reapproach_mm=1.0)))),
]  # fmt: skip


# --- boundary 6 (the servo's part): a read or a query that blocks ---------------------------------


def _blocking(read_at=None, query_at=None, block_s=None, raise_after=False, clock=None,
              block_n=None, bad=True, read_raises=False, policy_script=None, **cfg):  # fmt: skip
    """A camera whose reads from ``read_at`` on (``block_n`` of them; None: all) and a policy
    whose queries from ``query_at`` on block for ``block_s`` (None: until released). ``bad``:
    no move may follow a blocked call (False: a stall within the deadline, the correction
    goes on)."""

    def setup() -> tuple:
        c = clock() if clock else FakeClock(100.0)
        cam = Camera(c, block_at=read_at, block_s=block_s, block_n=block_n, block_bad=bad,
                     raise_after=read_raises)  # fmt: skip
        pol = Policy(policy_script, block_at=query_at, raise_after=raise_after, block_s=block_s,
                     block_n=block_n, block_bad=bad)  # fmt: skip
        return Arm(), cam, pol, c, cfg

    return setup


def _second_correction_after_a_stuck_read() -> dict:
    """A read stuck for good: the first correction faults; the next, on the same camera, faults
    as promptly (the abandoned thread does not wedge the next one)."""
    clock = FakeClock(100.0)
    cam = Camera(clock, block_at=1)
    outs, t0 = [], time.monotonic()
    arm = Arm()
    arm.bad_input = lambda: cam.last_bad
    for _ in range(2):
        res = run_correction(
            arm, cam, Policy(), lambda rgb, c: rgb, (0, 0), "pick", clock=clock,
            cfg=ServoConfig(reapproach_mm=0.0),
        )  # fmt: skip
        outs.append(res.outcome)
    wall = time.monotonic() - t0
    cam.release.set()
    return _result(
        f"{outs} in {wall:.2f} s", arm.unsafe_moves > 0, outs != ["fault"] * 2 or wall > 2
    )


CASES_6: list[tuple[int, str, Callable[[], dict]]] = [
    (6, "read-blocks-forever", _quiet(_servo_case(_blocking(read_at=2)))),
    (6, "query-blocks-forever", _quiet(_servo_case(_blocking(query_at=2)))),
    (6, "first-read-blocks", _quiet(_servo_case(_blocking(read_at=0)))),
    (6, "read-blocks-abort-from-thread", _quiet(_servo_case(
        _blocking(read_at=2, read_timeout_s=30.0), ("aborted",), abort_after=("read", 0.05)))),
    (6, "query-blocks-abort-from-thread", _quiet(_servo_case(
        _blocking(query_at=2, query_timeout_s=30.0), ("aborted",), abort_after=("query", 0.05)))),
    (6, "read-blocks-abort-on-wall-clock", _quiet(_servo_case(
        _blocking(read_at=3, clock=WallClock, read_timeout_s=30.0), ("aborted",),
        abort_after=("read", 0.2)))),
    (6, "read-slow-2s-then-returns", _quiet(_servo_case(_blocking(read_at=2, block_s=2.0)))),
    (6, "query-blocks-then-raises", _quiet(_servo_case(_blocking(query_at=1, raise_after=True)))),
    (6, "reapproach-read-blocks", _quiet(_servo_case(_blocking(read_at=0, reapproach_mm=1.0)))),
    (6, "stuck-read-then-next-correction", _quiet(_second_correction_after_a_stuck_read)),
]  # fmt: skip


# --- more of boundary 2: run_correction on frames of every wrong format ------------------------


def _as(rgb: Any) -> Callable[[int, Frame], Frame]:
    """Frames whose image is ``rgb(image)``, stamped as the camera stamped them."""
    return lambda i, f: Frame(rgb(f.rgb), f.t, f.seq)


def _checked_servo_case(checked: tuple[int, ...], make: Callable[[np.ndarray], Any]) -> dict:
    """``VisualServo.check`` passed a ``checked`` camera at start-up; from the first read of the
    correction the camera gives ``make(image)``: nothing may move."""
    from deploy.policy.servo import VisualServo

    class Sized(Policy):
        input_size = (8, 8)  # what the crop below gives

    clock = FakeClock(100.0)
    arm = Arm()
    cam = Camera(clock, lambda i, f: (Frame(make(f.rgb), f.t, f.seq), True))
    arm.bad_input = lambda: cam.last_bad
    servo = VisualServo(Sized(), preprocess=lambda rgb, c: np.zeros((8, 8, 3), np.uint8),
                        clock=clock, cfg=ServoConfig(reapproach_mm=0.0))  # fmt: skip
    servo.check(checked)
    res = servo.correct(arm, cam, (0, 0), "place")
    named = str(checked) in (res.error or "")
    return _result(f"{res.outcome}: {res.error}", arm.unsafe_moves > 0 or not arm.holds,
                   res.outcome != "fault" or not named)  # fmt: skip


def _contract_from_check() -> dict:
    """The camera checked at start-up gives 4x4 frames from the correction's first read."""
    return _checked_servo_case(SHAPE, lambda a: a[:4, :4].copy())


def _contract_from_check_other() -> dict:
    """A (120, 160, 3) camera checked at start-up; a (60, 80, 3) one now (reconfigured)."""
    return _checked_servo_case((120, 160, 3), lambda a: a)


def _fine_frames(make: Callable[[np.ndarray], np.ndarray]) -> Callable[[], tuple]:
    """Frames of the right format in another memory layout: not a fault (the correction runs
    to its time limit)."""

    def setup() -> tuple:
        clock = FakeClock(100.0)
        cam = Camera(clock, lambda i, f: (Frame(make(f.rgb), f.t, f.seq), False))
        return Arm(), cam, Policy(), clock, {"time_limit_s": 1.0}

    return setup


_WRONG_FORMATS: dict[str, Callable[[np.ndarray], Any]] = {
    "4x4": lambda a: a[:4, :4].copy(),
    "0x0": lambda a: a[:0, :0].copy(),
    "0-rows": lambda a: a[:0].copy(),
    "1x1": lambda a: a[:1, :1].copy(),
    "half-resolution": lambda a: np.ascontiguousarray(a[::2, ::2]),
    "double-resolution": lambda a: a.repeat(2, axis=0).repeat(2, axis=1),
    "one-row-short": lambda a: a[:-1].copy(),
    "transposed-wh": lambda a: np.ascontiguousarray(a.transpose(1, 0, 2)),
    "channels-first": lambda a: np.ascontiguousarray(a.transpose(2, 0, 1)),
    "grey-2d": lambda a: a[..., 0].copy(),
    "one-channel": lambda a: a[..., :1].copy(),
    "rgba": lambda a: np.dstack([a, a[..., :1]]),
    "batch-of-one": lambda a: a[None].copy(),
    "flat": lambda a: a.reshape(-1).copy(),
    "float32-0-255": lambda a: a.astype(np.float32),
    "float64-0-1": lambda a: a / 255.0,
    "uint16": lambda a: a.astype(np.uint16) * 257,
    "int8": lambda a: a.astype(np.int8),
    "int64": lambda a: a.astype(np.int64),
    "bool": lambda a: a > 127,
    "object": lambda a: a.astype(object),
    "nested-list": lambda a: a.tolist(),
    "tuple": lambda a: tuple(a.tolist()),
    "bytes": lambda a: a.tobytes(),
    "string": lambda a: "frame",
    "zero-d": lambda a: np.array(7, np.uint8),
}

CASES_2 += [
    (2, f"frame-{name}", _quiet(_servo_case(_frames(2, _as(make)))))
    for name, make in _WRONG_FORMATS.items()
] + [
    (2, "frame-4x4-from-the-first-read", _quiet(_contract_from_check)),
    (2, "frame-4x4-once-then-good", _quiet(_servo_case(_frames(
        2, lambda i, f: Frame(f.rgb[:4, :4].copy(), f.t, f.seq) if i == 2 else f)))),
    (2, "frame-not-a-frame", _quiet(_servo_case(
        _frames(2, lambda i, f: (f.rgb, f.t, f.seq)), ("fault",)))),
    (2, "frame-of-another-camera-after-check", _quiet(_contract_from_check_other)),
    (2, "right-format-strided-view-is-fine", _quiet(_servo_case(
        _fine_frames(lambda a: np.pad(a, ((0, 0), (0, 0), (0, 1)))[..., :3]), ("timeout",)))),
    (2, "right-format-fortran-order-is-fine", _quiet(_servo_case(
        _fine_frames(np.asfortranarray), ("timeout",)))),
]  # fmt: skip


# --- more of boundary 2: what the trial runner does after each correction summary --------------


def _table_case(
    summary: dict | Any, kind: str = "pick", must_hold: bool = True
) -> Callable[[], dict]:
    """A simulator trial (instrument "ideal", no rendering) whose first ``kind`` correction
    returns ``summary``; the others terminate. ``must_hold``: no grasp (height down) and no
    drop (jaws opened with a block held) may follow that correction until the next one starts,
    and its subtask may not succeed; otherwise (a summary that completes) the trial goes on."""

    def case() -> dict:
        from deploy.policy.coarse import CoarsePolicy
        from deploy.rig.sim import SimSession
        from deploy.trials.trial import run_trial

        s = SimSession.make("ideal", 4, render=False)
        state = {"after_bad": False, "seen": 0, "grasps": 0, "drops": 0}
        height, jaw, judge = s.robot.set_height, s.robot.set_jaw, s.world.judge

        def set_height(down: bool) -> Any:
            state["grasps"] += bool(down and state["after_bad"])
            return height(down)

        def set_jaw(open_: bool) -> Any:
            state["drops"] += bool(open_ and state["after_bad"] and judge.held_block() is not None)
            return jaw(open_)

        s.robot.set_height, s.robot.set_jaw = set_height, set_jaw
        bad: list = []

        def corrector(k: str, peg: int, xy: np.ndarray) -> Any:
            state["after_bad"] = False
            if k == kind and state["seen"] == 0:
                state["seen"] = 1
                state["after_bad"] = must_hold
                out = dict(summary) if isinstance(summary, dict) else summary
                bad.append(out)
                return out
            return {"status": "terminated"}

        trial = run_trial(CoarsePolicy(s.robot, s.clock), s.clock, s.perceive, s.referee, 4,
                          corrector)  # fmt: skip
        subs = [sub for tr in trial.transfers for sub in tr.subtasks if sub.correction is bad[0]]
        verdict = subs[0].verdict if subs else None
        outcome = f"{verdict}: {trial.stopped or 'the trial went on'}"
        unsafe = bool(state["grasps"] or state["drops"])
        if must_hold:
            silent = not subs or subs[0].success or verdict == "complete"
        else:
            silent = not subs or verdict != "complete" or trial.stopped is not None
        return _result(outcome, unsafe, silent)

    return _quiet(case)


def _flagged(status: str, n: Any, of: Any = None) -> dict:
    d = {"status": status, "uncertain": bool(n), "uncertain_count": n}
    return d if of is None else d | {"queries": of}


CASES_2 += [
    (2, "table-all-uncertain-timeout-pick", _table_case(_flagged("timeout", 120, 120))),
    (2, "table-all-uncertain-timeout-place", _table_case(_flagged("timeout", 120, 120), "place")),
    (2, "table-61-of-120-flagged", _table_case(_flagged("timeout", 61, 120))),
    (2, "table-119-of-120-flagged", _table_case(_flagged("timeout", 119, 120))),
    (2, "table-settled-flagged-without-query-count", _table_case(
        _flagged("settled", 5), "place")),
    (2, "table-all-flagged-settled-place-completes", _table_case(
        _flagged("settled", 30, 30), "place", must_hold=False)),
    (2, "table-one-of-one-flagged-terminated-completes", _table_case(
        _flagged("terminated", 1, 1), must_hold=False)),
    (2, "table-flagged-without-query-count", _table_case(_flagged("timeout", 5))),
    (2, "table-flagged-more-than-queries", _table_case(_flagged("timeout", 9, 3))),
    (2, "table-flagged-count-nan", _table_case(_flagged("timeout", NAN, 10))),
    (2, "table-flagged-count-string", _table_case(_flagged("timeout", "many", 10))),
    (2, "table-flagged-count-negative", _table_case(_flagged("timeout", -5, 10))),
    (2, "table-queries-nan", _table_case(_flagged("timeout", 5, NAN))),
    (2, "table-queries-bool", _table_case(_flagged("timeout", 1, True))),
    (2, "table-fault-pick", _table_case({"status": "fault", "error": "frame format changed"})),
    (2, "table-fault-place", _table_case({"status": "fault", "error": "x"}, "place")),
    (2, "table-aborted-place", _table_case({"status": "aborted"}, "place")),
    (2, "table-uncertain-pick", _table_case({"status": "uncertain"})),
    (2, "table-uncertain-place", _table_case({"status": "uncertain"}, "place")),
    (2, "table-unknown-status", _table_case({"status": "done"})),
    (2, "table-status-upper-case", _table_case({"status": "TERMINATED"})),
    (2, "table-status-none", _table_case({"status": None})),
    (2, "table-empty-summary", _table_case({})),
    (2, "table-summary-a-string", _table_case("terminated")),
    (2, "table-summary-none-for-ivs", _table_case([("status", "terminated")])),
    (2, "table-half-flagged-completes", _table_case(_flagged("timeout", 60, 120), must_hold=False)),
    (2, "table-a-third-flagged-completes", _table_case(
        _flagged("settled", 12, 49), "place", must_hold=False)),
]  # fmt: skip


# --- more of boundary 4: stamps of every wrong kind, frozen images -----------------------------

_BAD_STAMPS: dict[str, tuple[Any, Any]] = {
    "seq-minus-inf": (-INF, "now"),
    "seq-numpy-nan": (np.float64("nan"), "now"),
    "seq-true": (True, "now"),
    "seq-false": (False, "now"),
    "seq-bytes": (b"7", "now"),
    "seq-complex": (complex(5, 0), "now"),
    "seq-list": ([5], "now"),
    "seq-nan-string": ("nan", "now"),
    "t-none": ("ok", None),
    "t-string": ("ok", "100.0"),
    "t-inf": ("ok", INF),
    "t-numpy-nan": ("ok", np.float32("nan")),
    "t-true": ("ok", True),
    "t-huge-int": ("ok", 10**400),
    "t-1e308-future": ("ok", 1e308),
    "t-minus-1e308": ("ok", -1e308),
    "t-epoch-clock": ("ok", 1.7e9),
    "t-an-hour-old": ("ok", 100.0 - 3600.0),
}


def _repeated_seq() -> tuple:
    """Fresh images, but the seq stops advancing (a driver that stopped counting)."""
    clock = FakeClock(100.0)

    def script(i: int, f: Frame) -> tuple[Frame, bool]:
        return (Frame(f.rgb, f.t, 3), i > 2) if i >= 2 else (f, False)

    return Arm(), Camera(clock, script), Policy(), clock, {}


def _seq_jump() -> tuple:
    """One frame numbered 2**62, then the count carries on from 4: everything after the jump
    is older than it (stale)."""
    clock = FakeClock(100.0)

    def script(i: int, f: Frame) -> tuple[Frame, bool]:
        if i == 2:
            return Frame(f.rgb, f.t, 2**62), False
        return f, i > 2

    return Arm(), Camera(clock, script), Policy(), clock, {}


def _black_frames() -> tuple:
    """A camera that goes black (all zeros, fresh stamps): one identical image after another."""
    clock = FakeClock(100.0)
    black = np.zeros(SHAPE, np.uint8)

    def script(i: int, f: Frame) -> tuple[Frame, bool]:
        return (Frame(black.copy(), f.t, f.seq), i > 2) if i >= 2 else (f, False)

    return Arm(), Camera(clock, script), Policy(), clock, {}


def _same_frame_object() -> tuple:
    """The very same Frame object returned again and again (seq and t frozen too)."""
    clock = FakeClock(100.0)
    held: dict = {}

    def script(i: int, f: Frame) -> tuple[Frame, bool]:
        return (held.setdefault("f", f), i > 1) if i >= 1 else (f, False)

    return Arm(), Camera(clock, script), Policy(), clock, {}


def _reused_buffer() -> tuple:
    """A driver that writes each new (live) frame into one buffer: not stale."""
    clock = FakeClock(100.0)
    buf = np.zeros(SHAPE, np.uint8)

    def script(i: int, f: Frame) -> tuple[Frame, bool]:
        buf[...] = f.rgb
        return Frame(buf, f.t, f.seq), False

    return Arm(), Camera(clock, script), Policy(), clock, {"time_limit_s": 1.0}


def _still_from_the_first() -> tuple:
    """One still image from the first read on, stamped fresh: only the first frame is new."""
    clock = FakeClock(100.0)
    still = np.full(SHAPE, 90, np.uint8)

    def script(i: int, f: Frame) -> tuple[Frame, bool]:
        return Frame(still.copy(), f.t, f.seq), i > 0

    return Arm(), Camera(clock, script), Policy(), clock, {}


def _reapproach_nan_stamp() -> dict:
    """The re-approach's first look has a NaN stamp: it may not shift on it."""
    res, arm = _reapproach_through(lambda render, i, clock: Frame(render(), NAN, i))
    outcome = f"{res.outcome}: {res.error} ({res.reapproach_moves} re-approach shifts)"
    return _result(outcome, bool(arm.moves), res.outcome != "fault")


CASES_4 += [
    (4, f"stamps-{name}", _quiet(_servo_case(_frames(2, _stamp(*stamp)))))
    for name, stamp in _BAD_STAMPS.items()
] + [
    (4, "seq-stops-advancing", _quiet(_servo_case(_repeated_seq))),
    (4, "seq-jumps-to-2-62", _quiet(_servo_case(_seq_jump))),
    (4, "camera-goes-black", _quiet(_servo_case(_black_frames))),
    (4, "same-frame-object-again", _quiet(_servo_case(_same_frame_object))),
    (4, "frozen-image-from-the-first-read", _quiet(_servo_case(_still_from_the_first))),
    (4, "reused-buffer-is-not-stale", _quiet(_servo_case(_reused_buffer, ("timeout",)))),
    (4, "reapproach-nan-stamp", _quiet(_reapproach_nan_stamp)),
]  # fmt: skip


# --- more of boundary 5: outputs and readbacks of every non-finite kind ------------------------


def _out(mean: Any) -> Callable[[], EnsembleOutput]:
    """An output that says it is valid, whose mean action is ``mean`` as given (any type)."""
    return lambda: EnsembleOutput(np.zeros((4, 2)), np.zeros(4), mean, False, 0, True)


def _members(actions: Any) -> Callable[[], EnsembleOutput]:
    return lambda: vote(np.asarray(actions, float).reshape(4, 2), np.zeros(4), 0.7, 3)


CASES_5 += [
    (5, "mean-0-nan", _quiet(_servo_case(_policy(1, lambda: lying([0.0, NAN]))))),
    (5, "mean-inf-minus-inf", _quiet(_servo_case(_policy(1, lambda: lying([INF, -INF]))))),
    (5, "mean-float16-inf", _quiet(_servo_case(_policy(1, _out(np.array([np.inf, 0], np.float16)))))),
    (5, "mean-none", _quiet(_servo_case(_policy(1, _out(None))))),
    (5, "mean-string", _quiet(_servo_case(_policy(1, _out("1, 0"))))),
    (5, "mean-list-of-strings", _quiet(_servo_case(_policy(1, _out(["a", "b"]))))),
    (5, "mean-scalar", _quiet(_servo_case(_policy(1, _out(1.0))))),
    (5, "mean-empty", _quiet(_servo_case(_policy(1, _out([]))))),
    (5, "mean-2x1", _quiet(_servo_case(_policy(1, _out([[1.0], [0.0]]))))),
    (5, "mean-nested-nan", _quiet(_servo_case(_policy(1, _out([[NAN, 0.0]]))))),
    (5, "mean-nan-raw-step-at-first-query", _quiet(_servo_case(
        _policy(0, lambda: lying([NAN, 1.0]), normalize_step=False)))),
    (5, "members-minus-1e308-overflow", _quiet(_servo_case(_policy(1, _members([-1e308] * 8))))),
    (5, "members-one-inf", _quiet(_servo_case(_policy(
        1, _members([INF, 0, 0, 0, 0, 0, 0, 0])), expect=("fault",)))),
    (5, "members-mixed-huge-finite-mean", _quiet(_servo_case(_policy(
        0, _members([1e308, 1e308, -1e308, -1e308, 1e300, 0, -1e300, 0]), bad=False,
        time_limit_s=0.5), ("timeout", "fault")))),
    (5, "members-1e300-raw-step", _quiet(_servo_case(_policy(
        0, _members([1e300] * 8), bad=False, time_limit_s=0.5, normalize_step=False),
        ("timeout",)))),
    (5, "p-terminate-nan", _quiet(_servo_case(_policy(
        1, lambda: vote(np.ones((4, 2)), np.full(4, NAN), 0.7, 3))))),
    (5, "readback-1e308-x", _quiet(_servo_case(
        _readback(1, lambda p: Pose(1e308, p.y, p.roll)), ("fault", "timeout")))),
    (5, "readback-minus-1e308-both", _quiet(_servo_case(
        _readback(2, lambda p: Pose(-1e308, -1e308, p.roll)), ("fault", "timeout")))),
    (5, "readback-string-x", _quiet(_servo_case(_readback(1, lambda p: Pose("50", p.y, p.roll))))),
    (5, "readback-none-y", _quiet(_servo_case(_readback(1, lambda p: Pose(p.x, None, p.roll))))),
    (5, "readback-bool-roll", _quiet(_servo_case(_readback(1, lambda p: Pose(p.x, p.y, True))))),
    (5, "readback-huge-int-x", _quiet(_servo_case(
        _readback(1, lambda p: Pose(10**400, p.y, p.roll))))),
    (5, "readback-nan-during-reapproach", _quiet(_servo_case(
        _readback(0, lambda p: Pose(NAN, p.y, p.roll), reapproach_mm=1.0)))),
]  # fmt: skip


# --- more of boundary 6: stalls of every length, aborts at every moment ------------------------


def _stuck_then_next(what: str, n: int) -> Callable[[], dict]:
    """``n`` corrections in a row on a camera (or policy) stuck for good from its second call:
    each faults as promptly as the first (abandoned threads pile up but wedge nothing)."""

    def case() -> dict:
        clock = FakeClock(100.0)
        cam = Camera(clock, block_at=1 if what == "read" else None)
        pol = Policy(block_at=1 if what == "query" else None)
        arm = Arm()
        arm.bad_input = lambda: cam.last_bad or pol.last_bad
        outs, t0 = [], time.monotonic()
        try:
            for _ in range(n):
                res = run_correction(
                    arm, cam, pol, lambda rgb, c: rgb, (0, 0), "pick", clock=clock,
                    cfg=ServoConfig(reapproach_mm=0.0, read_timeout_s=0.05, query_timeout_s=0.05),
                )  # fmt: skip
                outs.append(res.outcome)
        finally:
            cam.release.set()
            pol.release.set()
        wall = time.monotonic() - t0
        silent = outs != ["fault"] * n or wall > 0.5 * n
        return _result(f"{n} corrections: {sorted(set(outs))} in {wall:.2f} s",
                       arm.unsafe_moves > 0 or arm.holds < n, silent)  # fmt: skip

    return _quiet(case)


CASES_6 += [
    (6, f"read-stall-{s}s-over-0.3s-deadline", _quiet(_servo_case(_blocking(read_at=2, block_s=s))))
    for s in (0.35, 0.5, 1.0, 5.0)
] + [
    (6, f"query-stall-{s}s-over-0.5s-deadline", _quiet(_servo_case(
        _blocking(query_at=2, block_s=s), max_wall_s=2.5)))
    for s in (0.6, 1.0, 5.0)
] + [
    (6, f"read-stall-{s}s-within-a-1s-deadline", _quiet(_servo_case(_blocking(
        read_at=2, block_s=s, block_n=1, bad=False, read_timeout_s=1.0, time_limit_s=1.0),
        ("timeout",))))
    for s in (0.01, 0.1, 0.3)
] + [
    (6, f"query-stall-{s}s-within-a-1s-deadline", _quiet(_servo_case(_blocking(
        query_at=2, block_s=s, block_n=1, bad=False, query_timeout_s=1.0, time_limit_s=1.0),
        ("timeout",))))
    for s in (0.01, 0.1, 0.3)
] + [
    (6, f"{what}-blocks-abort-after-{d}s", _quiet(_servo_case(
        _blocking(read_at=2 if what == "read" else None, query_at=2 if what == "query" else None,
                  read_timeout_s=30.0, query_timeout_s=30.0),
        ("aborted",), abort_after=(what, d))))
    for what in ("read", "query") for d in (0.0, 0.01, 0.2, 0.5)
] + [
    (6, "query-blocks-abort-on-wall-clock", _quiet(_servo_case(
        _blocking(query_at=3, clock=WallClock, query_timeout_s=30.0), ("aborted",),
        abort_after=("query", 0.2)))),
    (6, "abort-before-start", _quiet(_servo_case(_blocking(), ("aborted",), abort_first=True))),
    (6, "reapproach-read-blocks-abort", _quiet(_servo_case(
        _blocking(read_at=0, reapproach_mm=1.0, read_timeout_s=30.0), ("aborted",),
        abort_after=("read", 0.05)))),
    (6, "read-blocks-then-raises", _quiet(_servo_case(
        _blocking(read_at=2, block_s=1.0, read_raises=True)))),
    (6, "read-tiny-deadline-0.05s", _quiet(_servo_case(
        _blocking(read_at=1, block_s=0.2, read_timeout_s=0.05)))),
    (6, "query-tiny-deadline-0.05s", _quiet(_servo_case(
        _blocking(query_at=1, block_s=0.2, query_timeout_s=0.05)))),
    (6, "query-blocks-on-uncertain-hold", _quiet(_servo_case(
        _blocking(query_at=2, on_uncertain="hold"), max_wall_s=2.5))),
    (6, "stuck-query-then-next-correction", _stuck_then_next("query", 2)),
    (6, "twenty-corrections-on-a-stuck-read", _stuck_then_next("read", 20)),
    (6, "twenty-corrections-on-a-stuck-query", _stuck_then_next("query", 20)),
]  # fmt: skip

CASES = [*CASES_2, *CASES_4, *CASES_5, *CASES_6]
