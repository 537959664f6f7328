"""The daemon's session: one loaded model and one connected backend (simulator or dVRK).

``build_session(cfg)`` (a ``SessionConfig``) is what ``ivs-deploy serve`` calls. A session runs
one motion job at a time (the daemon serialises them); every wait goes through an abortable
clock, so an abort stops a coarse motion as well as a correction within one control tick, and
the robot holds. ``check_subtask`` refuses, before anything moves, a subtask the session cannot
do in its current state (a pick while holding a block, a place with empty jaws, a simulator pick
without a block id).

The correction loop's pace comes from the model (rate, step) but never beyond this deploy's
limits (``deploy.policy.onnx_policy.MAX_RATE_HZ``, ``MAX_LAMBDA_MM``, ``MAX_SPEED_MM_S``): a session
whose resolved servo settings exceed them refuses to start.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from deploy.core.kit import PEGS_MM
from deploy.core.timing import CycleTimer
from deploy.policy.coarse import CoarseConfig, CoarsePolicy, PickPlan
from deploy.policy.onnx_policy import MAX_LAMBDA_MM, MAX_RATE_HZ, MAX_SPEED_MM_S
from deploy.policy.servo import ServoConfig, VisualServo
from deploy.rig.hardware import HardwareConfig
from deploy.trials.trial import pick, place, run_trial, summarize
from deploy.vision.perception import PerceptionError
from deploy.vision.registration import load_registration

log = logging.getLogger(__name__)


BACKENDS = ("sim", "dvrk")


class Aborted(RuntimeError):
    """The current job was aborted; the robot holds."""


class SubtaskRefused(ValueError):
    """A subtask this session will not start in its current state; ``status`` is the HTTP
    status the daemon answers (409: wrong state now, 422: never possible on this backend)."""

    def __init__(self, message: str, status: int = 409) -> None:
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class SessionConfig:
    """What ``build_session`` needs: the model, how to query it, and the backend."""

    model: str  # the exported ONNX ensemble
    ensemble_size: int | None = None  # use the first K members (None: all)
    threads: int = 1  # onnxruntime intra-op threads
    omega: float | None = None  # termination threshold override (None: the model's)
    kappa: int | None = None  # members that must agree override (None: the model's)
    backend: str = "sim"  # "sim" (sim2d) or "dvrk"
    instrument: str = "A"  # sim: instrument profile name or TOML path
    sim_seed: int = 0  # sim: seed of the first scene
    realtime: bool = False  # sim: pace simulated time to the wall clock
    #: dvrk: which arm and camera (``deploy.rig.hardware.HardwareConfig``; None: its defaults)
    hardware: HardwareConfig | None = None
    #: the servo's re-approach gate (docs/DEPLOY.md, "Re-approach"; 0: off). None: the servo's
    #: default in sim, off on the dVRK: its tool detector is fitted to simulated frames, so it
    #: moves a real arm only when someone has checked it on that camera and turned it on.
    reapproach_mm: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.model, str) or not self.model:
            raise ValueError("SessionConfig.model must be a path")
        if self.backend not in BACKENDS:
            raise ValueError(
                f"SessionConfig.backend must be one of {BACKENDS}, got {self.backend!r}"
            )
        for name, lo in (("threads", 1), ("ensemble_size", 1), ("kappa", 1)):
            v = getattr(self, name)
            if v is None and name != "threads":
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"SessionConfig.{name} must be an integer >= {lo}, got {v!r}")
        if self.omega is not None and not (
            isinstance(self.omega, (int, float))
            and math.isfinite(self.omega)
            and 0 < self.omega <= 1
        ):
            raise ValueError(f"SessionConfig.omega must be in (0, 1], got {self.omega!r}")
        r = self.reapproach_mm
        if r is not None and not (
            isinstance(r, (int, float)) and not isinstance(r, bool) and math.isfinite(r) and r >= 0
        ):
            raise ValueError(f"SessionConfig.reapproach_mm must be a number >= 0, got {r!r}")

    def servo_config(self) -> ServoConfig:
        """The daemon's servo settings (``daemon_servo_config``)."""
        return daemon_servo_config(self.backend, self.reapproach_mm)


def daemon_servo_config(backend: str, reapproach_mm: float | None = None) -> ServoConfig:
    """The servo a daemon session runs: no per-tick trace, and the re-approach at
    ``reapproach_mm``, or when None at the servo's default in sim and off on the dVRK."""
    r = reapproach_mm
    if r is None:
        r = ServoConfig.reapproach_mm if backend == "sim" else 0.0
    return ServoConfig(record_trace=False, reapproach_mm=float(r))


def check_pace(servo_cfg: ServoConfig) -> None:
    """Refuse resolved servo settings beyond this deploy's limits (docs/DEPLOY.md, Limits)."""
    rate, step, speed = servo_cfg.rate_hz or 0.0, servo_cfg.step_mm or 0.0, servo_cfg.speed_mm_s
    if rate > MAX_RATE_HZ:
        raise ValueError(f"correction rate {rate} Hz is over the limit MAX_RATE_HZ={MAX_RATE_HZ}")
    if min(step, servo_cfg.max_step_mm) > MAX_LAMBDA_MM:
        raise ValueError(
            f"corrective step {step} mm is over the limit MAX_LAMBDA_MM={MAX_LAMBDA_MM}"
        )
    if speed is not None and speed > MAX_SPEED_MM_S:
        raise ValueError(
            f"correction speed {speed} mm/s is over the limit MAX_SPEED_MM_S={MAX_SPEED_MM_S}"
        )


class AbortableClock:
    """Wraps a clock; every sleep checks the job's abort event (and optionally paces a simulated
    clock to wall time, so a simulated robot behaves like a real one)."""

    def __init__(self, inner: Any, realtime: bool = False) -> None:
        self.inner, self.realtime = inner, realtime
        self.abort: threading.Event | None = None
        self._wall0: float | None = None
        self._sim0 = 0.0

    def now(self) -> float:
        return self.inner.now()

    def sleep(self, dt: float) -> None:
        self.sleep_until(self.now() + dt)

    def sleep_until(self, t: float) -> None:
        if self.abort is not None and self.abort.is_set():
            raise Aborted("aborted")
        if self.realtime:
            if self._wall0 is None:
                self._wall0, self._sim0 = time.monotonic(), self.inner.now()
            lag = (t - self._sim0) - (time.monotonic() - self._wall0)
            if lag > 0:
                time.sleep(min(lag, 0.1))
        self.inner.sleep_until(t)


class RobotSession:
    """Trials and single subtasks with IVS corrections on one backend."""

    def __init__(
        self,
        backend: str,
        robot: Any,
        camera: Any,
        clock: Any,
        policy: Any,
        perceive: Any = None,
        referee: Any = None,
        world: Any = None,
        servo_cfg: ServoConfig | None = None,
        coarse_cfg: CoarseConfig | None = None,
        realtime: bool = False,
    ) -> None:
        self.backend, self.robot, self.camera, self.policy = backend, robot, camera, policy
        self.world, self.perceive_fn, self.referee = world, perceive, referee
        self.clock = AbortableClock(clock, realtime=realtime)
        self.servo = VisualServo(
            policy, clock=self.clock, cfg=servo_cfg or ServoConfig(record_trace=False)
        )
        check_pace(self.servo.cfg)
        self.servo.check(camera.read().rgb.shape)
        self.coarse = CoarsePolicy(robot, self.clock, coarse_cfg)
        self.timer = CycleTimer()
        self.counts = {"trials": 0, "subtasks": 0, "corrections": 0, "aborts": 0, "errors": 0}
        self.last: dict | None = None
        self._held: PickPlan | None = None

    # --- helpers ------------------------------------------------------------------------------
    def _correct(self, kind: str, peg_xy: np.ndarray, abort: threading.Event) -> dict:
        center = self.camera.world_to_pixel(np.asarray(peg_xy, dtype=float))
        res = self.servo.correct(
            self.robot, self.camera, center, kind, abort=abort, timer=self.timer
        )
        self.counts["corrections"] += 1
        if res.outcome == "aborted":
            raise Aborted("aborted during correction")
        return res.to_dict()

    def _corrector(self, abort: threading.Event):
        """The trial runner's corrector hook: a visual-servo correction on this backend."""
        return lambda kind, peg, xy: self._correct(kind, xy, abort)

    def _job(self, abort: threading.Event, fn):
        self.clock.abort = abort
        try:
            out = fn()
            self.last = out
            return out
        except Aborted:
            self.counts["aborts"] += 1
            self.last = {"status": "aborted"}
            return self.last
        except Exception:
            self.counts["errors"] += 1
            raise
        finally:  # every way out of a job leaves the robot holding
            self.clock.abort = None
            self.robot.hold()

    # --- the session interface ------------------------------------------------------------------
    @property
    def sees(self) -> bool:
        """Whether this session localises blocks (the simulator, or the dVRK with an RGB-D
        camera and a registration): trials and block-level subtasks need it."""
        return self.perceive_fn is not None and self.referee is not None

    def check_subtask(self, *, kind: str, peg: int | None, block: int | None) -> None:
        """Refuse (``SubtaskRefused``) a subtask that cannot start now; called before the job."""
        if not self.sees:
            if peg is None:
                raise SubtaskRefused("on the dVRK a subtask needs the target peg id 'peg'", 422)
            return
        if kind == "pick":
            if self._held is not None:
                raise SubtaskRefused(
                    f"the jaws hold block {self._held.block_id}: place it before the next pick"
                )
            if block is None:
                raise SubtaskRefused(
                    f"on the {self.backend} backend a pick needs the block id 'block'", 422
                )
        elif self._held is None:
            raise SubtaskRefused("place needs a block in the jaws: run a pick first")
        elif peg is None:
            raise SubtaskRefused("place needs the target peg id 'peg'", 422)

    def run_trial(self, *, seed: int, abort: threading.Event) -> dict:
        if not self.sees:
            raise ValueError(
                "full trials on the dVRK need an RGB-D camera and a registration with a board "
                "frame (serve --registration FILE; docs/DEPLOY.md)"
            )

        def go() -> dict:
            if self.world is not None:
                self.world.reset(int(seed))
            t0 = time.perf_counter()
            trial = run_trial(
                self.coarse,
                self.clock,
                self.perceive_fn,
                self.referee,
                int(seed),
                self._corrector(abort),
            )
            self.counts["trials"] += 1
            s = summarize("ivs", self.backend, int(seed), [trial], time.perf_counter() - t0)
            if trial.stopped:
                return {"status": "stopped", "reason": trial.stopped, "summary": s}
            return {"status": "done", "summary": s}

        return self._job(abort, go)

    def run_subtask(
        self, *, kind: str, peg: int | None, block: int | None, abort: threading.Event
    ) -> dict:
        def go() -> dict:
            self.counts["subtasks"] += 1
            if not self.sees:
                # dVRK without perception: correct and complete at the current pose.
                if peg is None:
                    raise ValueError("on the dVRK a subtask needs the target peg id")
                corr = self._correct(kind, PEGS_MM[int(peg)], abort)
                if corr["status"] == "terminated":
                    (self.coarse.complete_pick if kind == "pick" else self.coarse.complete_place)()
                return {"status": corr["status"], "correction": corr}
            corrector = self._corrector(abort)
            self.check_subtask(kind=kind, peg=peg, block=block)
            if kind == "pick":
                if block is None:
                    raise ValueError("pick needs a block id")
                try:
                    seen = self.perceive_fn().blocks
                except PerceptionError as e:
                    return {"status": "stopped", "reason": f"perception refused a frame: {e}"}
                b = next((b for b in seen if b.block_id == int(block)), None)
                if b is None or b.peg_id is None:
                    raise ValueError(f"block {block} is not seen on a peg")
                try:
                    sub, plan = pick(
                        self.coarse, self.perceive_fn, self.referee, b.block_id, b.peg_id, corrector
                    )
                except PerceptionError as e:
                    return {"status": "stopped", "reason": f"perception refused a frame: {e}"}
                self._held = plan if sub.success else None
                return {"status": "done", "success": sub.success, "correction": sub.correction}
            if self._held is None:
                raise ValueError("place needs a block in the jaws: run a pick first")
            if peg is None:
                raise ValueError("place needs a peg id")
            try:
                sub = place(
                    self.coarse, self.perceive_fn, self.referee, self._held, int(peg), corrector
                )
            except PerceptionError as e:  # refused before the drop: the block stays held
                if self.robot.jaw_open():
                    self._held = None
                return {"status": "stopped", "reason": f"perception refused a frame: {e}"}
            self._held = None
            return {"status": "done", "success": sub.success, "correction": sub.correction}

        return self._job(abort, go)

    def abort(self) -> None:
        self.robot.hold()

    def status(self) -> dict:
        p = self.robot.commanded_pose()
        return {
            "backend": self.backend,
            "model": str(getattr(self.policy, "path", "")),
            "members": getattr(self.policy, "members", None),
            "commanded_pose": {"x": p.x, "y": p.y, "roll": p.roll},
            "busy": bool(self.robot.is_busy()),
            "last": self.last,
        }

    def metrics(self) -> dict:
        return {"counts": dict(self.counts), "timing": self.timer.summary()}

    def close(self) -> None:
        self.robot.hold()
        for what in (self.robot, self.camera):
            try:
                if callable(getattr(what, "disconnect", None)):
                    what.disconnect()
            except Exception as e:  # pragma: no cover - best effort at shutdown
                log.warning("disconnect failed: %s", e)


def build_session(cfg: SessionConfig) -> RobotSession:
    """``ivs-deploy serve``: load the model once (warm), connect the backend."""
    from deploy.policy.onnx_policy import OnnxEnsemble

    policy = OnnxEnsemble(
        cfg.model,
        members=cfg.ensemble_size,
        threads=cfg.threads,
        omega=cfg.omega,
        kappa=cfg.kappa,
    )
    if cfg.backend == "sim":
        from deploy.rig.sim import SimSession

        s = SimSession.make(cfg.instrument, cfg.sim_seed, render=True)
        return RobotSession(
            "sim",
            s.robot,
            s.camera,
            s.clock,
            policy,
            perceive=s.perceive,
            referee=s.referee,
            world=s.world,
            servo_cfg=cfg.servo_config(),
            realtime=cfg.realtime,
        )
    from deploy.core.clock import WallClock
    from deploy.rig.hardware import build_hardware

    hw = cfg.hardware or HardwareConfig()
    clock = WallClock()
    robot, camera = build_hardware(hw, clock)
    robot.connect()
    try:
        camera.connect()
        reg = load_registration(hw.registration) if hw.registration else None
        return dvrk_session(robot, camera, clock, policy, reg, cfg.servo_config())
    except BaseException:
        robot.disconnect()
        raise


def dvrk_session(
    robot: Any,
    camera: Any,
    clock: Any,
    policy: Any,
    registration: Any = None,
    servo_cfg: ServoConfig | None = None,
) -> RobotSession:
    """The dVRK session: with an RGB-D camera (``deploy.vision.rgbd.RgbdHeightCamera``) and a
    registration that has a board frame, trials and block subtasks run through perception
    (``deploy.trials.vision_trial``); otherwise subtasks correct at the current pose only.
    ``servo_cfg`` None: ``daemon_servo_config("dvrk")``, the re-approach off."""
    from deploy.vision.rgbd import RgbdHeightCamera

    if servo_cfg is None:
        servo_cfg = daemon_servo_config("dvrk")
    from deploy.trials.vision_trial import vision_trial_parts

    if registration is None or not isinstance(camera, RgbdHeightCamera):
        if registration is not None:
            log.warning("the camera gives no depth: trials need an RGB-D camera")
        return RobotSession("dvrk", robot, camera, clock, policy, servo_cfg=servo_cfg)
    perceive, referee = vision_trial_parts(camera, registration, clock, robot)
    return RobotSession(
        "dvrk",
        robot,
        camera.colour(),
        clock,
        policy,
        perceive=perceive,
        referee=referee,
        servo_cfg=servo_cfg,
    )
