"""The correction phase of IVS: a paced visual-servo loop on the Robot/Camera/Clock protocols.

One correction (paper section IV, "correction phase"):

    re-approach (once, before the loop; ``reapproach_mm > 0`` and a subtask in
              ``reapproach_subtasks``): find the tool's tip in the full frame
              (deploy/vision/tool_tip.py); while it is farther than ``reapproach_mm`` from the
              approach point (where the plan wanted it), shift the setpoint by minus that error,
              ``reapproach_short_mm`` short of it (at most ``reapproach_moves`` shifts, inside
              the radius disk), so that a tool the approach left outside the ensemble's crop
              comes back into it. The ensemble's 20 mm crop cannot see a tool 10 mm beyond the
              wall it should grasp; the loop would walk blind.
    repeat at rate_hz on absolute deadlines of the injected clock:
        capture   frame = camera.read()                       (newest frame)
        preprocess crop = preprocess(frame.rgb, center_px)    (the shared deploy.policy.preprocess)
        infer     out = policy.query(crop, subtask)           (ensemble: mean action, votes)
        if out.terminate: stop   (confirm_ticks > 1: only once that many ticks in a row voted;
                                  the tool holds still on an unconfirmed vote)
        command   robot.move_to(commanded_pose + step)         (non-blocking; the robot keeps
                                                               moving while the next frame is taken)

Safety (all counted in the result, all on purpose testable):

- the commanded position never leaves a disk of ``radius_mm`` around the approach point (the
  commanded pose when the correction started); targets outside are projected onto its rim;
- each step is at most ``max_step_mm`` long;
- after ``time_limit_s`` without termination the correction ends as ``timeout`` (a recorded
  failure, never an endless loop);
- a correction (of a subtask in ``settle_subtasks``: places by default) that keeps commanding
  moves but whose setpoints over the last ``settle_s`` all lie within ``settle_mm`` of their
  mean has converged without a vote: it ends as ``settled`` (recorded like a timeout, and
  completed from there like one) instead of dithering in place until the time limit;
- a policy output it marks invalid (NaN/Inf), a stale frame (a non-finite ``seq`` or ``t``, a
  repeated or older ``seq``, older than ``max_frame_age_s`` or stamped more than that in the
  future, or an image bit-identical to the last fresh one: a live sensor never repeats its noise) or a missing frame (``read`` raised or
  returned None) makes the robot hold for that tick; ``max_consecutive_faults`` such ticks in a
  row end the correction as ``fault``;
- the frame format is a contract: uint8 (H, W, 3), of the shape ``VisualServo.check`` passed at
  start-up (or, without it, of the correction's first frame). A frame of another shape or dtype
  ends the correction as ``fault`` at once, the message naming both (a camera that changed format
  does not recover). A swapped-channel (BGR) image has the right shape: the model's safety signal
  is what sees it, and the trial runner does not complete a correction dominated by it;
- a non-finite target (a non-finite mean action of an output that says it is valid, a non-finite
  commanded pose, or arithmetic that overflowed) ends the correction as ``fault`` at once and is
  never sent;
- ``camera.read()`` and ``policy.query()`` run on a worker thread of the correction under
  wall-clock deadlines (``read_timeout_s``, ``query_timeout_s``; wall clock because a blocked call
  does not advance a simulated one): one that has not returned by then is abandoned on that
  (daemon) thread and ends the correction as ``fault``; the loop does not wait on it;
- an ``abort`` event is checked every tick (and once more right before commanding), and every few
  milliseconds while a read or a query is running, which ends the correction as ``aborted``;
- ``robot.hold()`` runs in ``finally`` whatever happens, exceptions included;
- the safety signal (deploy/policy/uncertainty.py, when the model carries it): a query whose members
  disagree beyond the fitted threshold, or whose crop is unlike the training crops, is
  ``uncertain``. ``on_uncertain = "hold"``: an uncertain tick neither moves nor terminates, and
  ``uncertain_ticks`` of them in a row end the correction as ``uncertain`` (the trial runner
  then holds, as after a fault). ``"report"``: the loop servoes as usual and only counts them;
  ``"ignore"``: not counted.

Corrections are relative to ``robot.commanded_pose()`` (the setpoint; on the dVRK ``setpoint_cp``),
never to an encoder estimate; the re-approach alone uses a camera estimate of the tip, and only
to shift the setpoint by what it sees.
"""

from __future__ import annotations

import logging
import math
import numbers
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from deploy.core.clock import WallClock
from deploy.core.interfaces import Camera, Clock, Frame, Pose, Robot
from deploy.core.timing import CycleTimer, Rate
from deploy.policy.onnx_policy import EnsembleOutput
from deploy.vision.tool_tip import ToolTipConfig, locate_tool_tip

log = logging.getLogger(__name__)

#: (rgb uint8 (H, W, 3), center_px (2,) = (u, v)) -> crop uint8 (S, S, 3)
PreprocessFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

OUTCOMES = ("terminated", "timeout", "settled", "aborted", "fault", "uncertain")
ON_UNCERTAIN = ("hold", "report", "ignore")
#: Hold ticks (the first three) and the faults that end a correction at once (the last three).
FAULT_KINDS = (
    "missing_frame",
    "stale_frame",
    "invalid_output",
    "wrong_format",
    "non_finite",
    "blocked",
)
#: How often a wait on a running read or query looks at the abort event (s, wall clock).
ABORT_POLL_S = 0.01


class Policy(Protocol):
    """What the loop needs from a policy (``OnnxEnsemble`` satisfies it; tests use fakes)."""

    def query(self, crop: np.ndarray, subtask: str) -> EnsembleOutput: ...


@dataclass(frozen=True)
class ServoConfig:
    """Parameters of one correction. ``None`` fields come from the model's metadata."""

    rate_hz: float | None = None  # corrective updates per second (None: metadata rate_hz, 10)
    step_mm: float | None = None  # lambda, length of one corrective step (None: metadata, 1 mm)
    normalize_step: bool = True  # True: step = step_mm * unit(mean action); False: mean action
    max_step_mm: float = 1.5  # hard clip on one step's length
    # Limits of one correction. 14 mm / 12 s: an instrument with real-size errors at twice the
    # shipped magnitudes leaves its worst approaches 10-13 mm from the goal (docs/WORLD.md).
    radius_mm: float = 14.0  # never command farther than this from the approach point
    time_limit_s: float = 12.0  # no termination by then -> outcome "timeout"
    max_frame_age_s: float = 0.25  # frames older than this (on the loop's clock) are stale
    max_consecutive_faults: int = 10  # this many hold ticks in a row -> outcome "fault"
    # A frame whose image is bit-identical to the last fresh one is stale: a live sensor never
    # repeats its noise. False only for a source without sensor noise that may legitimately
    # repeat itself (a noise-free renderer, a still test image).
    identical_frames_stale: bool = True
    # Wall-clock deadlines (s) on the two calls that can block; a call past its deadline is
    # abandoned on the correction's worker thread and ends the correction as "fault".
    read_timeout_s: float | None = None  # None: 3 tick periods (0.3 s at 10 Hz)
    query_timeout_s: float = 0.5  # an ensemble query takes 5-30 ms on a CPU (docs/DEPLOY.md)
    speed_mm_s: float | None = None  # move speed (None: pace * step_mm * rate_hz)
    # Fraction of one step per tick the arm is asked to move at when speed_mm_s is None. Below 1
    # each step is replaced by the next before it finishes, as on the dVRK, whose trajectory
    # generator does not complete a 1 mm move in one 0.1 s tick: 0.4 gives the paper's pace of
    # about 3 mm/s (2.17 mm in 0.70 s per pick correction) in the simulator's min-jerk moves.
    pace: float = 0.4
    min_action_mm: float = 1e-6  # a mean action shorter than this commands nothing
    record_trace: bool = True  # keep a per-tick trace in the result
    # What an uncertain query does (the model's safety signal; no effect without one): "hold"
    # holds on it and ends the correction as "uncertain" after uncertain_ticks in a row,
    # "report" only counts it, "ignore" neither.
    on_uncertain: str = "report"
    uncertain_ticks: int = 3  # consecutive uncertain ticks before "hold" ends the correction
    # Ticks in a row whose query votes to terminate before the correction ends (1 = the paper's
    # rule: the first vote ends it). On a vote not yet confirmed the tool holds still, so the
    # next frame looks at the same pose; a tick without a vote resets the count.
    confirm_ticks: int = 1
    # A correction of a subtask in settle_subtasks that keeps moving but whose setpoints over the
    # last settle_s all lie within settle_mm of their mean ends as "settled": it has converged
    # without a vote (a straight move at the default 4 mm/s strays 6 mm from its 3 s window's
    # mean; a place hovering at its peg, 1-2 mm). Places only by default: a drop seats from
    # within 2.95 mm of the peg, while a pick that hovers far from its block may still find it
    # (docs/WORLD.md). settle_s = 0 turns it off (the paper's loop: vote or time limit).
    settle_s: float = 3.0
    settle_mm: float = 2.0
    settle_subtasks: tuple[str, ...] = ("place",)
    # The re-approach before the loop (see the module docstring): shift the setpoint by the tip
    # error seen in the full frame while it exceeds reapproach_mm (0 turns it off). 6 mm: inside
    # it the tool is in the crop with room, and on the shipped instruments (mean errors of
    # 2-3.5 mm) the paper's loop almost always runs unchanged (docs/WORLD.md, "Re-approach").
    reapproach_mm: float = 6.0
    reapproach_moves: int = 2  # at most this many shifts
    reapproach_short_mm: float = 3.0  # each shift stops this far short of the error seen
    reapproach_speed_mm_s: float = 10.0
    reapproach_settle_s: float = 0.1  # wait after a shift before the next frame is judged
    reapproach_subtasks: tuple[str, ...] = ("pick",)
    tool_tip: ToolTipConfig = ToolTipConfig()

    def __post_init__(self) -> None:
        for name in (
            "max_step_mm",
            "radius_mm",
            "time_limit_s",
            "max_frame_age_s",
            "pace",
            "reapproach_speed_mm_s",
            "query_timeout_s",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"ServoConfig.{name} must be a positive number, got {v!r}")
        for name in (
            "settle_s",
            "settle_mm",
            "reapproach_mm",
            "reapproach_short_mm",
            "reapproach_settle_s",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"ServoConfig.{name} must be a number >= 0, got {v!r}")
        if self.settle_s > 0 and self.settle_mm <= 0:
            raise ValueError("ServoConfig.settle_mm must be positive when settle_s is on")
        for name in ("settle_subtasks", "reapproach_subtasks"):
            v = getattr(self, name)
            if isinstance(v, str) or not all(isinstance(k, str) for k in v):
                raise ValueError(
                    f"ServoConfig.{name} must be a sequence of subtask names, got {v!r}"
                )
        if not isinstance(self.tool_tip, ToolTipConfig):
            raise ValueError(f"ServoConfig.tool_tip must be a ToolTipConfig, got {self.tool_tip!r}")
        for name in ("rate_hz", "step_mm", "speed_mm_s", "read_timeout_s"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"ServoConfig.{name} must be None or positive, got {v!r}")
        if not isinstance(self.identical_frames_stale, bool):
            raise ValueError(
                "ServoConfig.identical_frames_stale must be True or False, got "
                f"{self.identical_frames_stale!r}"
            )
        if self.max_consecutive_faults < 1:
            raise ValueError("ServoConfig.max_consecutive_faults must be >= 1")
        if self.on_uncertain not in ON_UNCERTAIN:
            raise ValueError(
                f"ServoConfig.on_uncertain must be one of {ON_UNCERTAIN}, got {self.on_uncertain!r}"
            )
        for name, lo in (("uncertain_ticks", 1), ("confirm_ticks", 1), ("reapproach_moves", 0)):
            t = getattr(self, name)
            if isinstance(t, bool) or not isinstance(t, int) or t < lo:
                raise ValueError(f"ServoConfig.{name} must be an integer >= {lo}, got {t!r}")

    def resolve(self, policy: object) -> ServoConfig:
        """Fill ``None`` rate/step/speed from the policy's metadata (``rate_hz``, ``lambda_mm``),
        and the read deadline from the rate."""
        rate = self.rate_hz or float(getattr(policy, "rate_hz", None) or 10.0)
        step = self.step_mm or float(getattr(policy, "lambda_mm", None) or 1.0)
        speed = self.speed_mm_s or self.pace * step * rate
        read = self.read_timeout_s or 3.0 / rate
        return replace(self, rate_hz=rate, step_mm=step, speed_mm_s=speed, read_timeout_s=read)


@dataclass(frozen=True)
class Tick:
    """One control tick of a correction (kept when ``record_trace``)."""

    t: float  # loop clock at the start of the tick
    # "move", "terminate", "confirm", "hold:<fault kind>", "hold:uncertain", "noop",
    # "fault:<fault kind>" (a fault that ended the correction at once)
    event: str
    frame_seq: int | None = None
    votes: int | None = None
    action: tuple[float, float] | None = None  # mean action (mm)
    target: tuple[float, float] | None = None  # commanded target after clipping (mm)


@dataclass(frozen=True)
class CorrectionResult:
    """What one correction did. ``outcome`` is one of ``OUTCOMES``."""

    outcome: str
    subtask: str
    updates: int  # corrective moves commanded
    time_s: float  # loop-clock time from start to end
    distance_mm: float  # path length of the commanded pose during the correction
    start: Pose  # commanded pose when the correction began (the approach point)
    end: Pose  # commanded pose when it ended
    faults: dict[str, int]  # hold ticks by kind (FAULT_KINDS)
    step_clips: int  # steps shortened to max_step_mm
    radius_clips: int  # targets pulled back inside radius_mm
    timing: dict[str, Any]  # CycleTimer.summary() of this correction
    config: dict[str, Any]  # the resolved ServoConfig
    trace: tuple[Tick, ...] = field(default=(), repr=False)
    error: str | None = None  # set if an exception ended it (outcome "fault")
    # The safety signal (all zero / None when the model has none or on_uncertain is "ignore"):
    uncertain: bool = False  # any tick flagged uncertain
    uncertain_count: int = 0  # ticks flagged uncertain
    max_disagreement: float | None = None  # largest disagreement score of the correction
    max_ood: float | None = None  # largest crop OOD score of the correction
    # The re-approach (not counted in updates or distance_mm, which are the loop's):
    reapproach_moves: int = 0  # setpoint shifts made
    reapproach_distance_mm: float = 0.0  # their path length
    seen_error_mm: float | None = None  # tip error first seen in the full frame (None: not looked
    # or no tool found)
    queries: int = 0  # policy queries the loop made (uncertain_count counts among these)

    @property
    def terminated(self) -> bool:
        return self.outcome == "terminated"

    def to_dict(self, trace: bool = False) -> dict[str, Any]:
        """JSON-ready dict (the per-tick trace only when asked). ``status`` repeats ``outcome``."""
        d = asdict(self)
        d["status"] = self.outcome
        d["start"] = asdict(self.start)
        d["end"] = asdict(self.end)
        if not trace:
            d.pop("trace")
        return d


def clip_step(step: np.ndarray, max_len: float) -> tuple[np.ndarray, bool]:
    """Shorten ``step`` to at most ``max_len``; return it and whether it was clipped."""
    n = float(np.linalg.norm(step))
    if n > max_len:
        return step * (max_len / n), True
    return step, False


def clip_to_disk(p: np.ndarray, center: np.ndarray, radius: float) -> tuple[np.ndarray, bool]:
    """Project ``p`` onto the closed disk (center, radius); return it and whether it moved."""
    d = p - center
    n = float(np.linalg.norm(d))
    if n > radius:
        return center + d * (radius / n), True
    return p, False


def run_correction(
    robot: Robot,
    camera: Camera,
    policy: Policy,
    preprocess: PreprocessFn,
    center_px: np.ndarray | tuple[float, float],
    subtask: str,
    *,
    clock: Clock | None = None,
    cfg: ServoConfig = ServoConfig(),
    abort: threading.Event | None = None,
    timer: CycleTimer | None = None,
    frame_shape: tuple[int, ...] | None = None,
) -> CorrectionResult:
    """Run one visual-servo correction until termination, timeout, abort or fault.

    Args:
        robot, camera: the backend (sim2d, the dVRK adapter or fakes), already connected; the
            robot should be at the approach point (the correction is bounded around where it
            starts).
        policy: ``query(crop, subtask) -> EnsembleOutput`` (e.g. ``OnnxEnsemble``).
        preprocess: ``(rgb, center_px) -> crop``; see ``preprocess_from_policy``.
        center_px: pixel (u, v) of the target peg in the camera image (from perception).
        subtask: "pick" or "place".
        clock: pacing clock (default: wall clock); the simulator passes its own.
        cfg: limits and rates; ``None`` fields are resolved from the policy's metadata.
        abort: set from another thread to end the correction within one tick.
        timer: optional CycleTimer to accumulate into (e.g. one for a whole evaluation).
        frame_shape: the (H, W, 3) every frame must have (``VisualServo.check``'s); None: the
            correction's first frame sets it.

    Returns a ``CorrectionResult``. The robot is left holding in every case. Camera errors count
    as missing frames; an exception from preprocess, policy or robot propagates (after the hold).
    """
    run = _Correction(
        robot,
        camera,
        policy,
        preprocess,
        center_px,
        subtask,
        clock or WallClock(),
        cfg.resolve(policy),
        abort or threading.Event(),
        frame_shape,
    )
    try:
        return run.run()
    finally:
        if timer is not None:
            timer.merge(run.timer)


def _pair(v: np.ndarray) -> tuple[float, float]:
    return float(v[0]), float(v[1])


def _finite_number(v: object) -> bool:
    """A real number (not a bool) that is finite: what a frame's ``seq`` and ``t`` must be."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # an int too large for a float
        return False


def _finite_pose(p: Pose) -> bool:
    return all(_finite_number(v) for v in (p.x, p.y, p.roll))


def _describe(rgb: object) -> str:
    """A frame's image in words: its shape and dtype, or its type when it is no array."""
    if isinstance(rgb, np.ndarray):
        return f"{tuple(rgb.shape)} {rgb.dtype}"
    return f"a {type(rgb).__name__}"


class _End(Exception):
    """Ends the correction at once: ``outcome``, the one-line ``message`` of its result and, for
    a fault, its kind (``FAULT_KINDS``)."""

    def __init__(self, outcome: str, message: str, kind: str | None = None) -> None:
        super().__init__(message)
        self.outcome, self.message, self.kind = outcome, message, kind


class _Calls:
    """The correction's worker thread: runs each camera read and policy query while the loop
    waits for it under a wall-clock deadline, looking at the abort event as it waits.

    A call past its deadline (or running when the abort comes) is abandoned: its thread is a
    daemon thread, left to finish (or not) on its own, and this correction makes no further call.
    """

    def __init__(self, name: str, abort: threading.Event) -> None:
        self.abort = abort
        self.stuck: str | None = None  # the call that was abandoned
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._serve, name=name, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            fn, box, done = job
            try:
                box.append((True, fn()))
            except BaseException as e:  # handed to the waiting loop, which re-raises it
                box.append((False, e))
            done.set()

    def call(self, fn: Callable[[], Any], timeout_s: float, what: str) -> Any:
        """``fn()``'s result (or its exception), or ``_End`` when it blocks past ``timeout_s``
        ("fault") or an abort comes while it runs ("aborted")."""
        if self.stuck is not None:  # pragma: no cover - every abandon ends the correction
            raise _End("fault", f"the {self.stuck} is still blocked")
        box: list[tuple[bool, Any]] = []
        done = threading.Event()
        self._jobs.put((fn, box, done))
        deadline = time.monotonic() + timeout_s
        while not done.wait(ABORT_POLL_S):
            if self.abort.is_set():
                self.stuck = what
                raise _End("aborted", f"aborted while the {what} was running (abandoned)")
            if time.monotonic() >= deadline:
                self.stuck = what
                raise _End(
                    "fault",
                    f"the {what} did not return within {timeout_s:.2f} s (abandoned)",
                    "blocked",
                )
        ok, value = box[0]
        if ok:
            return value
        raise value

    def close(self) -> None:
        """Let the thread end once it is idle (at once, unless a call is still blocked)."""
        self._jobs.put(None)


class _Correction:
    """The state of one correction; ``run()`` is the loop, ``_tick()`` one control tick."""

    def __init__(
        self,
        robot: Robot,
        camera: Camera,
        policy: Policy,
        preprocess: PreprocessFn,
        center_px: np.ndarray | tuple[float, float],
        subtask: str,
        clock: Clock,
        cfg: ServoConfig,
        abort: threading.Event,
        frame_shape: tuple[int, ...] | None = None,
    ) -> None:
        assert cfg.rate_hz and cfg.step_mm and cfg.speed_mm_s, "cfg must be resolved"
        assert cfg.read_timeout_s, "cfg must be resolved"
        self.robot, self.camera, self.policy = robot, camera, policy
        self.preprocess, self.subtask, self.clock = preprocess, subtask, clock
        self.cfg, self.abort = cfg, abort
        self.rate_hz: float = cfg.rate_hz
        self.step_mm: float = cfg.step_mm
        self.speed: float = cfg.speed_mm_s
        self.center = np.asarray(center_px, dtype=float).reshape(2)
        self.timer = CycleTimer(period_s=1.0 / cfg.rate_hz)
        self.faults = dict.fromkeys(FAULT_KINDS, 0)
        self.trace: list[Tick] = []
        self.updates = 0
        self.distance = 0.0
        self.step_clips = 0
        self.radius_clips = 0
        self.consecutive_faults = 0
        self.uncertain_count = 0
        self.consecutive_uncertain = 0
        self.consecutive_votes = 0
        self.max_disagreement: float | None = None
        self.max_ood: float | None = None
        self.last_fault: str | None = None
        self.last_seq: int | None = None
        self.frame_shape = None if frame_shape is None else tuple(int(n) for n in frame_shape)
        self._last_image: bytes | None = None  # the last fresh frame's image (identical = stale)
        self.queries = 0
        self.calls: _Calls | None = None  # the worker thread, while the correction runs
        self.start = robot.commanded_pose()
        self.approach = self.start.xy()
        self._last_xy = self.approach.copy()  # commanded pose when the path was last measured
        # (t, x, y): the commanded pose at each recent move, before the move (the setpoint the
        # tool is at, not the step's target one lambda ahead of it)
        self._moves: deque[tuple[float, float, float]] = deque()
        self._may_settle = cfg.settle_s > 0 and subtask in cfg.settle_subtasks
        self.t_start = 0.0
        self.reapproach_moves = 0
        self.reapproach_distance = 0.0
        self.seen_error: float | None = None

    def run(self) -> CorrectionResult:
        cfg = self.cfg
        t_start = self.t_start = self.clock.now()
        log.debug(
            "correction %s: start (%.2f, %.2f) mm, crop centre (%.1f, %.1f) px, %.1f Hz, "
            "step %.2f mm, radius %.1f mm, limit %.1f s",
            self.subtask,
            self.start.x,
            self.start.y,
            self.center[0],
            self.center[1],
            self.rate_hz,
            self.step_mm,
            cfg.radius_mm,
            cfg.time_limit_s,
        )
        outcome = "fault"
        error: str | None = None
        self.calls = _Calls(f"servo-{self.subtask}", self.abort)
        try:
            if not _finite_pose(self.start):
                raise self._fault("non_finite", f"the commanded pose {self.start} is not finite")
            ended = self._reapproach() if self._may_reapproach() else None
            rate = Rate(self.clock, self.rate_hz)
            while ended is None:
                now = self.clock.now()
                if self.abort.is_set():
                    outcome = "aborted"
                    break
                if now - t_start >= cfg.time_limit_s - 1e-9:
                    outcome = "timeout"
                    break
                if self.consecutive_faults >= cfg.max_consecutive_faults:
                    outcome = "fault"
                    error = (
                        f"{self.consecutive_faults} faulty ticks in a row (last: {self.last_fault})"
                    )
                    break
                with self.timer.cycle():
                    ended = self._tick(now)
                if ended is not None:
                    break
                if rate.sleep():
                    self.timer.count_overrun()
            if ended is not None:
                outcome = ended
        except _End as e:
            outcome, error = e.outcome, e.message
            if e.kind is not None:
                self.faults[e.kind] += 1
                self._record(Tick(self.clock.now(), f"fault:{e.kind}"))
            log.error("correction %s ended %s: %s", self.subtask, outcome, error)
        finally:
            self.robot.hold()
            self.calls.close()
        end = self.robot.commanded_pose()
        if _finite_pose(end):
            self._travel(end)
        elapsed = self.clock.now() - t_start
        result = CorrectionResult(
            outcome=outcome,
            subtask=self.subtask,
            updates=self.updates,
            time_s=elapsed,
            distance_mm=self.distance,
            start=self.start,
            end=end,
            faults=dict(self.faults),
            step_clips=self.step_clips,
            radius_clips=self.radius_clips,
            timing=self.timer.summary(),
            config=asdict(cfg),
            trace=tuple(self.trace),
            error=error,
            uncertain=self.uncertain_count > 0,
            uncertain_count=self.uncertain_count,
            max_disagreement=self.max_disagreement,
            max_ood=self.max_ood,
            reapproach_moves=self.reapproach_moves,
            reapproach_distance_mm=self.reapproach_distance,
            seen_error_mm=self.seen_error,
            queries=self.queries,
        )
        log.debug(
            "correction %s %s: %d updates, %.2f s, %.2f mm, faults %s, clips step %d radius %d",
            self.subtask,
            outcome,
            self.updates,
            elapsed,
            self.distance,
            {k: v for k, v in self.faults.items() if v},
            self.step_clips,
            self.radius_clips,
        )
        return result

    # --- the re-approach ------------------------------------------------------------------
    def _may_reapproach(self) -> bool:
        cfg = self.cfg
        return (
            cfg.reapproach_mm > 0
            and self.subtask in cfg.reapproach_subtasks
            and callable(getattr(self.camera, "world_to_pixel", None))
        )

    def _reapproach(self) -> str | None:
        """Shift the setpoint by the tip error seen in the full frame while it exceeds
        ``reapproach_mm`` (see the module docstring). Returns an outcome only when the correction
        must end here (an abort, or the robot not coming to rest in the time limit); a frame
        without a tool, or one that cannot be read, leaves the setpoint to the loop."""
        cfg = self.cfg
        if self.abort.is_set():
            return "aborted"
        mapping = self._pixel_mapping(self.approach)
        if mapping is None:
            return None
        goal_px, jac = mapping
        inv = np.linalg.inv(jac)
        px_per_mm = math.sqrt(abs(float(np.linalg.det(jac))))
        last_seq: Any = None
        last_image: bytes | None = None
        for i in range(cfg.reapproach_moves + 1):
            frame = self._capture()
            if frame is None:
                return None
            stale, last_image = self._staleness(frame, self.clock.now(), last_seq, last_image)
            if stale is not None:  # from before the tool came to rest, or nothing new since
                log.warning("re-approach %s: no fresh frame (%s)", self.subtask, stale)
                return None
            last_seq = frame.seq
            tip = locate_tool_tip(frame.rgb, px_per_mm, cfg.tool_tip)
            if tip is None:
                log.debug("re-approach %s: no tool in the frame", self.subtask)
                return None
            # The error is the tip against where the approach meant it to be (the setpoint when
            # the correction began), so a second look measures what the first shift left.
            base = self._commanded_pose()
            seen = inv @ (tip.uv - goal_px)
            err = float(np.linalg.norm(seen))
            if not math.isfinite(err):
                return None
            if i == 0:
                self.seen_error = err
            if err <= cfg.reapproach_mm or i == cfg.reapproach_moves:
                return None
            shift = -seen * max(0.0, 1.0 - cfg.reapproach_short_mm / err)
            target, pulled = clip_to_disk(base.xy() + shift, self.approach, cfg.radius_mm)
            self.radius_clips += pulled
            log.debug(
                "re-approach %s: tip seen %.1f mm from the approach point; shifting the setpoint "
                "by (%.1f, %.1f) mm",
                self.subtask,
                err,
                *(target - base.xy()),
            )
            if self.abort.is_set():
                return "aborted"
            self._move(target, base.roll, cfg.reapproach_speed_mm_s)
            self.reapproach_moves += 1
            self._record(Tick(self.clock.now(), "reapproach", frame.seq, target=_pair(target)))
            ended = self._rest()
            now_xy = self._commanded_pose().xy()
            self.reapproach_distance += float(np.linalg.norm(now_xy - base.xy()))
            self._last_xy = now_xy  # the loop's path starts here
            if ended is not None:
                return ended
        return None

    def _rest(self) -> str | None:
        """Wait until the robot is idle and ``reapproach_settle_s`` more; None, or the outcome
        that ends the correction (abort, or the time limit passing first: the robot holds)."""
        cfg = self.cfg
        deadline = self.t_start + cfg.time_limit_s
        poll = 1.0 / self.rate_hz
        while self.robot.is_busy():
            if self.abort.is_set():
                return "aborted"
            if self.clock.now() >= deadline - 1e-9:
                return "timeout"
            self.clock.sleep_until(self.clock.now() + poll)
        self.clock.sleep_until(min(deadline, self.clock.now() + cfg.reapproach_settle_s))
        return "aborted" if self.abort.is_set() else None

    def _pixel_mapping(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The camera's mapping at ``xy``: its pixel and d(u, v)/d(x, y) in px per mm; None if
        unusable."""
        try:
            p0 = np.asarray(self.camera.world_to_pixel(xy), dtype=float).reshape(2)
            px = np.asarray(self.camera.world_to_pixel(xy + np.array([1.0, 0.0])), dtype=float)
            py = np.asarray(self.camera.world_to_pixel(xy + np.array([0.0, 1.0])), dtype=float)
            jac = np.stack([px.reshape(2) - p0, py.reshape(2) - p0], axis=1)
        except Exception as e:  # a camera without a usable mapping: no re-approach
            log.warning("re-approach off: the camera's world_to_pixel failed: %s", e)
            return None
        if not (np.all(np.isfinite(jac)) and np.all(np.isfinite(p0))):
            return None
        if abs(float(np.linalg.det(jac))) < 1e-6:
            return None
        return p0, jac

    # --- one tick --------------------------------------------------------------------------
    def _tick(self, now: float) -> str | None:
        """Capture, preprocess, infer, command. Returns an outcome if the correction ends."""
        with self.timer.section("capture"):
            frame = self._capture()
        if frame is None:
            return self._hold("missing_frame", now)
        stale, image = self._staleness(frame, now, self.last_seq, self._last_image)
        if stale is not None:
            return self._hold("stale_frame", now, frame.seq, stale)
        self.last_seq, self._last_image = frame.seq, image
        with self.timer.section("preprocess"):
            crop = self.preprocess(frame.rgb, self.center)
        with self.timer.section("infer"):
            out = self._query(crop)
        self.queries += 1
        if not out.valid:
            return self._hold("invalid_output", now, frame.seq)
        try:
            mean = np.asarray(out.mean_action, dtype=float)
        except (TypeError, ValueError):
            mean = np.full(1, np.nan)
        if mean.shape != (2,) or not np.all(np.isfinite(mean)):
            raise self._fault(
                "non_finite", f"the policy's mean action {mean.tolist()} is not a finite (x, y)"
            )
        self.consecutive_faults = 0
        if self._uncertain(out) and self.cfg.on_uncertain == "hold":
            self.robot.hold()
            self._record(Tick(now, "hold:uncertain", frame.seq, out.votes, _pair(out.mean_action)))
            if self.consecutive_uncertain >= self.cfg.uncertain_ticks:
                log.warning(
                    "correction %s: %d uncertain ticks in a row; holding",
                    self.subtask,
                    self.consecutive_uncertain,
                )
                return "uncertain"
            return None
        self.consecutive_votes = self.consecutive_votes + 1 if out.terminate else 0
        if out.terminate:
            if self.consecutive_votes >= self.cfg.confirm_ticks:
                self._record(Tick(now, "terminate", frame.seq, out.votes, _pair(out.mean_action)))
                return "terminated"
            self.robot.hold()  # a vote to confirm on the next frame, from this pose
            self._record(Tick(now, "confirm", frame.seq, out.votes, _pair(out.mean_action)))
            return None
        if self.abort.is_set():  # never command after an abort request
            return "aborted"
        with self.timer.section("command"):
            self._command(out, now, frame.seq, frame.t)
        if self._settled(now):
            log.debug(
                "correction %s settled: within %.1f mm for %.1f s without a termination vote",
                self.subtask,
                self.cfg.settle_mm,
                self.cfg.settle_s,
            )
            self._record(Tick(now, "settled", frame.seq, out.votes, _pair(out.mean_action)))
            return "settled"
        return None

    def _settled(self, now: float) -> bool:
        """True once the moves of the last ``settle_s`` stay within ``settle_mm`` of their mean
        (at least half the window's ticks were moves: holds and faults do not count as settling).
        """
        if not self._may_settle:
            return False
        cfg = self.cfg
        moves = self._moves
        while moves and moves[0][0] < now - cfg.settle_s - 1e-9:
            moves.popleft()
        if (
            now - self.t_start < cfg.settle_s - 1e-9
            or len(moves) < 0.5 * cfg.settle_s * self.rate_hz
        ):
            return False
        xy = np.array([(x, y) for _, x, y in moves])
        return float(np.max(np.linalg.norm(xy - xy.mean(axis=0), axis=1))) <= cfg.settle_mm

    def _uncertain(self, out: EnsembleOutput) -> bool:
        """Count the query's safety signal; True when it is flagged (and not ignored)."""
        if self.cfg.on_uncertain == "ignore":
            return False
        for name in ("disagreement", "ood"):
            v = getattr(out, name, None)
            if v is not None:
                best = getattr(self, f"max_{name}")
                setattr(self, f"max_{name}", float(v) if best is None else max(best, float(v)))
        if getattr(out, "uncertain", None) is not True:
            self.consecutive_uncertain = 0
            return False
        self.uncertain_count += 1
        self.consecutive_uncertain += 1
        return True

    def _capture(self) -> Frame | None:
        """The newest frame, None when there is none (a missing frame: the tick holds); raises
        ``_End`` for a frame of the wrong format, a read past its deadline, or an abort."""
        assert self.calls is not None
        try:
            frame = self.calls.call(self.camera.read, self.cfg.read_timeout_s, "camera read")
        except _End:
            raise
        except Exception as e:  # camera backends raise many kinds; all mean "no frame"
            log.warning("camera read failed: %s: %s", type(e).__name__, e)
            return None
        if frame is None or getattr(frame, "rgb", None) is None:
            return None
        self._check_format(frame.rgb)
        return frame

    def _query(self, crop: np.ndarray) -> EnsembleOutput:
        """``policy.query`` under its deadline (an exception it raises propagates)."""
        assert self.calls is not None
        return self.calls.call(
            lambda: self.policy.query(crop, self.subtask), self.cfg.query_timeout_s, "policy query"
        )

    def _check_format(self, rgb: object) -> None:
        """Raise ``_End("fault")`` unless ``rgb`` is uint8 (H, W, 3) of the contract's shape (the
        first frame's when none was given)."""
        ok = (
            isinstance(rgb, np.ndarray)
            and rgb.dtype == np.uint8
            and rgb.ndim == 3
            and rgb.shape[2] == 3
            and rgb.shape[0] > 0
            and rgb.shape[1] > 0
        )
        if ok and self.frame_shape is None:
            self.frame_shape = tuple(rgb.shape)
        if ok and tuple(rgb.shape) == self.frame_shape:
            return
        want = "uint8 (H, W, 3)" if self.frame_shape is None else f"{self.frame_shape} uint8"
        raise self._fault(
            "wrong_format", f"the camera's frame format changed: {_describe(rgb)}, not {want}"
        )

    def _staleness(
        self, frame: Frame, now: float, last_seq: Any, last_image: bytes | None
    ) -> tuple[str | None, bytes | None]:
        """Why ``frame`` is stale against the last fresh frame (its ``seq`` and image), or None;
        and the frame's image bytes (what the next frame is compared with; None when off)."""
        seq, t = frame.seq, frame.t
        if not (_finite_number(seq) and _finite_number(t)):
            return f"non-finite stamp (seq {seq!r}, t {t!r})", last_image
        if last_seq is not None and seq <= last_seq:
            return f"seq {seq} is not newer than {last_seq}", last_image
        if now - t > self.cfg.max_frame_age_s:
            return f"{now - t:.3f} s old", last_image
        if t - now > self.cfg.max_frame_age_s:  # another clock's stamp: its age says nothing
            return f"stamped {t - now:.3f} s in the future", last_image
        if not self.cfg.identical_frames_stale:
            return None, None
        image = frame.rgb.tobytes()  # a copy: a camera may reuse its buffer for the next frame
        if image == last_image:  # bytes compare stops at the first difference: a live frame's
            return "the image is bit-identical to the last one", last_image  # noise differs early
        return None, image

    def _hold(self, kind: str, now: float, seq: int | None = None, why: str = "") -> None:
        self.faults[kind] += 1
        self.consecutive_faults += 1
        self.last_fault = kind
        self.robot.hold()
        log.warning(
            "correction hold: %s%s at t=%.3f (%d in a row)",
            kind,
            f" ({why})" if why else "",
            now,
            self.consecutive_faults,
        )
        self._record(Tick(now, f"hold:{kind}", seq))
        return None

    @staticmethod
    def _fault(kind: str, message: str) -> _End:
        """The ``_End`` of a fault that ends the correction at once (``run`` counts it)."""
        return _End("fault", message, kind)

    def _commanded_pose(self) -> Pose:
        """``robot.commanded_pose()``, or ``_End("fault")`` when it is not finite."""
        base = self.robot.commanded_pose()
        if not _finite_pose(base):
            raise self._fault("non_finite", f"the commanded pose {base} is not finite")
        return base

    def _move(self, target: np.ndarray, roll: float, speed: float) -> Pose:
        """Send ``move_to`` to ``target`` unless it is not finite (then ``_End("fault")``)."""
        pose = Pose(float(target[0]), float(target[1]), float(roll))
        if not _finite_pose(pose):
            raise self._fault("non_finite", f"the target {pose} is not finite; not sent")
        return self.robot.move_to(pose, speed=speed)

    def _command(self, out: EnsembleOutput, now: float, seq: int, captured_t: float) -> None:
        cfg = self.cfg
        base = self._commanded_pose()
        self._travel(base)
        action = np.asarray(out.mean_action, dtype=float).reshape(2)
        norm = float(np.linalg.norm(action))
        if norm < cfg.min_action_mm:
            self._record(Tick(now, "noop", seq, out.votes, _pair(action)))
            return
        step = action * (self.step_mm / norm) if cfg.normalize_step else action
        step, clipped = clip_step(step, cfg.max_step_mm)
        self.step_clips += clipped
        target, pulled = clip_to_disk(base.xy() + step, self.approach, cfg.radius_mm)
        self.radius_clips += pulled
        if pulled and self.radius_clips == 1:
            log.warning(
                "correction target pulled back inside %.1f mm of the approach point", cfg.radius_mm
            )
        applied = self._move(target, base.roll, self.speed)
        self.timer.add_latency(self.clock.now() - float(captured_t))  # both on the loop clock
        self.updates += 1
        if self._may_settle:  # where the tool was sent from
            self._moves.append((now, float(base.x), float(base.y)))
        self._record(Tick(now, "move", seq, out.votes, _pair(action), (applied.x, applied.y)))

    def _travel(self, pose: Pose) -> None:
        """Add the commanded pose's motion since the last measurement to the path length."""
        xy = pose.xy()
        self.distance += float(np.linalg.norm(xy - self._last_xy))
        self._last_xy = xy

    def _record(self, tick: Tick) -> None:
        if self.cfg.record_trace:
            self.trace.append(tick)


class VisualServo:
    """A configured correction controller: policy + preprocessing + clock + limits.

    Build it once at startup (``check`` refuses incompatible parts), then call ``correct`` for
    each pick and place.
    """

    def __init__(
        self,
        policy: Policy,
        preprocess: PreprocessFn | None = None,
        clock: Clock | None = None,
        cfg: ServoConfig = ServoConfig(),
    ) -> None:
        self.policy = policy
        self.preprocess = preprocess if preprocess is not None else preprocess_from_policy(policy)
        self.clock = clock or WallClock()
        self.cfg = cfg.resolve(policy)
        self.frame_shape: tuple[int, ...] | None = None  # the contract, once ``check`` passed

    def check(self, frame_shape: tuple[int, ...]) -> None:
        """Refuse to start unless a frame of ``frame_shape`` preprocesses to what the policy takes.
        The shape is then the contract: every frame of every correction must have it.

        Raises ``ValueError`` naming both shapes.
        """
        check_preprocess(self.policy, self.preprocess, frame_shape)
        self.frame_shape = tuple(int(n) for n in frame_shape)

    def correct(
        self,
        robot: Robot,
        camera: Camera,
        center_px: np.ndarray | tuple[float, float],
        subtask: str,
        abort: threading.Event | None = None,
        timer: CycleTimer | None = None,
    ) -> CorrectionResult:
        return run_correction(
            robot,
            camera,
            self.policy,
            self.preprocess,
            center_px,
            subtask,
            clock=self.clock,
            cfg=self.cfg,
            abort=abort,
            timer=timer,
            frame_shape=self.frame_shape,
        )


def preprocess_from_config(cfg: Mapping[str, Any]) -> PreprocessFn:
    """Build ``(rgb, center_px) -> crop`` from a PreprocessConfig dict with ``deploy.policy.preprocess``
    (the one implementation shared with training)."""
    try:
        from deploy.policy import preprocess as pp
    except ImportError as e:  # pragma: no cover - only before deploy/policy/preprocess.py exists
        raise ImportError(
            "deploy.policy.preprocess is not available; it ships with ivs[deploy]"
        ) from e
    cls = pp.PreprocessConfig
    from_dict = getattr(cls, "from_dict", None)
    try:
        pcfg = from_dict(dict(cfg)) if callable(from_dict) else cls(**dict(cfg))
    except (TypeError, ValueError, KeyError) as e:
        raise ValueError(f"the model's preprocess config {dict(cfg)} is not valid here: {e}") from e

    def fn(rgb: np.ndarray, center_px: np.ndarray) -> np.ndarray:
        return pp.preprocess(rgb, center_px, pcfg)

    return fn


def preprocess_from_policy(policy: object) -> PreprocessFn:
    """The preprocessing the policy was trained with (its ``preprocess_config`` metadata)."""
    cfg = getattr(policy, "preprocess_config", None)
    if cfg is None:
        raise ValueError("policy carries no preprocess_config; pass preprocess= explicitly")
    return preprocess_from_config(cfg)


def check_preprocess(
    policy: object, preprocess: PreprocessFn, frame_shape: tuple[int, ...]
) -> None:
    """Run ``preprocess`` on a blank frame and check the crop matches ``policy.input_size``."""
    if len(frame_shape) != 3 or frame_shape[2] != 3:
        raise ValueError(f"camera frames must be (H, W, 3) RGB, got shape {frame_shape}")
    if min(int(frame_shape[0]), int(frame_shape[1])) < 1:
        raise ValueError(f"camera frames must not be empty, got shape {tuple(frame_shape)}")
    rgb = np.zeros(frame_shape, dtype=np.uint8)
    center = np.array([frame_shape[1] / 2.0, frame_shape[0] / 2.0])
    crop = preprocess(rgb, center)
    size = getattr(policy, "input_size", None)
    if not isinstance(crop, np.ndarray) or crop.dtype != np.uint8 or crop.ndim != 3:
        raise ValueError(f"preprocess must return a uint8 (H, W, 3) crop, got {type(crop)}")
    if size is not None and tuple(crop.shape) != (int(size[0]), int(size[1]), 3):
        raise ValueError(
            f"preprocess makes {tuple(crop.shape)} crops but the model takes "
            f"({size[0]}, {size[1]}, 3): the model and this deploy disagree on preprocessing"
        )
