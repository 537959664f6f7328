"""The daemon's session: one loaded model and one connected backend (simulator or dVRK).

``build_session(cfg)`` (a ``SessionConfig``) is what ``ivs-deploy serve`` calls. A session runs
one motion job at a time (the daemon serialises them); every wait goes through an abortable
clock, so an abort stops a coarse motion as well as a correction within one control tick, and
the robot holds. The robot sits behind a motion gate (``deploy.daemon.guard``): ``abort()``
holds it from the caller's thread at once, and after an abort no motion call of the job reaches
the arm, even from a job thread that was blocked and comes back late.

``check_subtask`` / ``check_trial`` refuse, before anything moves, what the session cannot do in
its current state: a pick while holding a block, a place with empty jaws, a simulator pick
without a block id, a subtask whose model head never trained (``policy.untrained_heads``), and
any pick, place or (off the simulator) trial while the jaws are *unknown*.

What the jaws hold (``status()["jaws"]``) follows what happened:

    empty     nothing held: at start, after a place or a release, after a trial on the simulator
              (the world is reset), after a pick stopped before its jaws closed
    holding   after a successful pick (block id and grasp plan), and after a place that held
              before its drop (a fault, the safety signal, a refused frame)
    unknown   after a pick stopped once its jaws had closed (the lift), an aborted or failed
              place, a trial that ended with the jaws closed; refuses pick, place and trials
              until the operator sends ``{"kind": "release"}`` (the jaws open where the tool
              is: what they hold drops there; then they are empty)

On the dVRK without perception the session does not know what a pick grasped (the caller does
the coarse part): the belief is ``untracked`` there, and becomes ``unknown`` the same ways.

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
from pathlib import Path
from typing import Any

import numpy as np

from deploy.core.kit import PEGS_MM
from deploy.core.timing import CycleTimer
from deploy.daemon.guard import Aborted, MotionGate
from deploy.policy.coarse import CoarseConfig, CoarsePolicy, PickPlan
from deploy.policy.onnx_policy import MAX_LAMBDA_MM, MAX_RATE_HZ, MAX_SPEED_MM_S
from deploy.policy.servo import ON_UNCERTAIN, ServoConfig, VisualServo
from deploy.rig.hardware import HardwareConfig
from deploy.trials.trial import pick, place, run_trial, summarize
from deploy.vision.perception import PerceptionError
from deploy.vision.registration import load_registration

log = logging.getLogger(__name__)


BACKENDS = ("sim", "dvrk", "sim-dvrk")


#: What a trial runs: the heads it needs.
TRIAL_SUBTASKS = ("pick", "place")
RELEASE_HINT = (
    'send POST /subtask {"kind": "release"} (the jaws open where the tool is; what they hold '
    "drops there) once the arm is somewhere that is safe"
)


@dataclass(frozen=True)
class Jaws:
    """The session's belief of what the jaws hold (module docstring)."""

    belief: str  # "empty" | "holding" | "unknown" | "untracked"
    plan: PickPlan | None = None  # holding: the grasp, which the place needs
    why: str | None = None  # unknown: what happened

    def view(self) -> dict[str, Any]:
        block = self.plan.block_id if self.plan is not None else None
        return {"belief": self.belief, "block": block, "why": self.why}


EMPTY = Jaws("empty")
UNTRACKED = Jaws("untracked")


def _unknown(what: str) -> Jaws:
    return Jaws("unknown", None, f"{what}: {RELEASE_HINT}")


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
    backend: str = "sim"  # "sim" (sim2d), "dvrk", or "sim-dvrk" (the dVRK path on a fake arm)
    instrument: str = "A"  # sim: instrument profile name or TOML path
    sim_seed: int = 0  # sim: seed of the first scene
    realtime: bool = False  # sim: pace simulated time to the wall clock
    #: dvrk: which arm and camera (``deploy.rig.hardware.HardwareConfig``; None: its defaults)
    hardware: HardwareConfig | None = None
    #: the servo's re-approach gate (docs/DEPLOY.md, "Re-approach"; 0: off). None: the servo's
    #: default in sim, off on the dVRK: its tool detector is fitted to simulated frames, so it
    #: moves a real arm only when someone has checked it on that camera and turned it on.
    reapproach_mm: float | None = None
    #: what an uncertain query does (``ServoConfig.on_uncertain``: hold, report, ignore). None:
    #: "hold" on the dVRK (a real arm stops on the model's safety signal), the servo's default
    #: ("report") in sim, where the paper's numbers were measured.
    on_uncertain: str | None = None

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
        if self.on_uncertain is not None and self.on_uncertain not in ON_UNCERTAIN:
            raise ValueError(
                f"SessionConfig.on_uncertain must be one of {ON_UNCERTAIN} or None, "
                f"got {self.on_uncertain!r}"
            )

    def servo_config(self) -> ServoConfig:
        """The daemon's servo settings (``daemon_servo_config``)."""
        return daemon_servo_config(self.backend, self.reapproach_mm, self.on_uncertain)


def default_on_uncertain(backend: str) -> str:
    """What an uncertain query does when ``--on-uncertain`` is not given: hold on the dVRK,
    the servo's default in sim."""
    return ServoConfig.on_uncertain if backend == "sim" else "hold"


def daemon_servo_config(
    backend: str, reapproach_mm: float | None = None, on_uncertain: str | None = None
) -> ServoConfig:
    """The servo a daemon session runs: no per-tick trace, the re-approach at ``reapproach_mm``
    (None: the servo's default in sim, off on the dVRK), and ``on_uncertain`` (None:
    ``default_on_uncertain(backend)``)."""
    r = reapproach_mm
    if r is None:
        r = ServoConfig.reapproach_mm if backend == "sim" else 0.0
    act = on_uncertain or default_on_uncertain(backend)
    return ServoConfig(record_trace=False, reapproach_mm=float(r), on_uncertain=act)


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
        self.gate = MotionGate(robot)
        self.backend, self.robot, self.camera, self.policy = backend, self.gate, camera, policy
        self.world, self.perceive_fn, self.referee = world, perceive, referee
        self.clock = AbortableClock(clock, realtime=realtime)
        self.servo = VisualServo(
            policy, clock=self.clock, cfg=servo_cfg or ServoConfig(record_trace=False)
        )
        check_pace(self.servo.cfg)
        self.servo.check(camera.read().rgb.shape)
        self.coarse = CoarsePolicy(self.gate, self.clock, coarse_cfg)
        self.timer = CycleTimer()
        self.counts = {"trials": 0, "subtasks": 0, "corrections": 0, "aborts": 0, "errors": 0}
        self.last: dict | None = None
        self.jaws: Jaws = EMPTY if self.sees else UNTRACKED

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

    def _job(self, abort: threading.Event, kind: str, fn):
        """Run ``fn`` as the gate's owner; every way out holds, and sets the belief of the jaws
        from what happened (``fn`` sets it on the ways it knows better)."""
        self.gate.open(abort)
        self.clock.abort = abort
        ended = "error"
        try:
            out = fn()
            ended = "done"
            self.last = out
            return out
        except Aborted:
            ended = "aborted"
            self.counts["aborts"] += 1
            self.last = {"status": "aborted"}
            return self.last
        except SubtaskRefused:  # refused before anything moved: the belief stands
            ended = "refused"
            raise
        except Exception:
            self.counts["errors"] += 1
            raise
        finally:  # every way out of a job leaves the robot holding
            if self.clock.abort is abort:
                self.clock.abort = None
            self.gate.close()
            self.robot.hold()
            if ended in ("aborted", "error"):
                self.jaws = self._after_stop(kind, self.jaws)

    def _after_stop(self, kind: str, before: Jaws) -> Jaws:
        """The belief after ``kind`` was aborted, failed or ended, from the jaw commands it
        issued (``before``: the belief when they started, or after the simulator's reset)."""
        log_ = self.gate.jaw_log
        opened = EMPTY if self.sees else UNTRACKED  # what an opening leaves
        if kind == "release":
            return opened if True in log_ else before
        if kind == "place":
            if True in log_:  # the jaws opened: what they held dropped
                return opened
            return _unknown("a place was stopped while carrying the block")
        if self.gate.closed_last:
            return _unknown(f"a {kind} was stopped after its jaws closed (a block may be held)")
        return opened if log_ else before

    # --- the session interface ------------------------------------------------------------------
    @property
    def sees(self) -> bool:
        """Whether this session localises blocks (the simulator, or the dVRK with an RGB-D
        camera and a registration): trials and block-level subtasks need it."""
        return self.perceive_fn is not None and self.referee is not None

    def _check_head(self, kinds: tuple[str, ...]) -> None:
        untrained = getattr(self.policy, "untrained_heads", frozenset()) or frozenset()
        for kind in kinds:
            if kind in untrained:
                raise SubtaskRefused(
                    f"the model's {kind!r} head never trained (its metadata says so): this "
                    f"daemon refuses {kind}s with it; export a model whose {kind} head trained"
                )

    def _check_known(self, what: str) -> None:
        if self.jaws.belief == "unknown":
            raise SubtaskRefused(
                f"what the jaws hold is unknown: {self.jaws.why}; no {what} until then"
            )

    def check_subtask(self, *, kind: str, peg: int | None, block: int | None) -> None:
        """Refuse (``SubtaskRefused``) a subtask that cannot start now; called before the job."""
        if kind == "release":
            if peg is not None or block is not None:
                raise SubtaskRefused("release takes no 'peg' or 'block'", 422)
            return
        self._check_head((kind,))
        self._check_known(kind)
        if not self.sees:
            if peg is None:
                raise SubtaskRefused("on the dVRK a subtask needs the target peg id 'peg'", 422)
            return
        held = self.jaws.plan
        if kind == "pick":
            if held is not None:
                raise SubtaskRefused(
                    f"the jaws hold block {held.block_id}: place it before the next pick"
                )
            if block is None:
                raise SubtaskRefused(
                    f"on the {self.backend} backend a pick needs the block id 'block'", 422
                )
        elif held is None:
            raise SubtaskRefused("place needs a block in the jaws: run a pick first")
        elif peg is None:
            raise SubtaskRefused("place needs the target peg id 'peg'", 422)

    def check_trial(self, *, seed: int) -> None:
        """Refuse (``SubtaskRefused``) a trial that cannot start now: an untrained head, or
        (off the simulator, which resets its world) jaws that are not known to be empty."""
        self._check_head(TRIAL_SUBTASKS)
        if self.world is not None or not self.sees:
            return  # the world is reset; or the trial is refused by what is missing
        self._check_known("trial")
        if self.jaws.plan is not None:
            raise SubtaskRefused(
                f"the jaws hold block {self.jaws.plan.block_id}: place it before a trial"
            )

    def run_trial(self, *, seed: int, abort: threading.Event) -> dict:
        if not self.sees:
            raise ValueError(
                "full trials on the dVRK need an RGB-D camera and a registration with a board "
                "frame (serve --registration FILE; docs/DEPLOY.md)"
            )

        def go() -> dict:
            self.check_trial(seed=seed)
            if self.world is not None:
                self.world.reset(int(seed))
                self.jaws = EMPTY  # the reset put every block back on its peg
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
            self.jaws = self._after_stop("trial", self.jaws)
            s = summarize("ivs", self.backend, int(seed), [trial], time.perf_counter() - t0)
            if trial.stopped:
                return {"status": "stopped", "reason": trial.stopped, "summary": s}
            return {"status": "done", "summary": s}

        return self._job(abort, "trial", go)

    def run_subtask(
        self, *, kind: str, peg: int | None, block: int | None, abort: threading.Event
    ) -> dict:
        def go() -> dict:
            self.check_subtask(kind=kind, peg=peg, block=block)
            self.counts["subtasks"] += 1
            if kind == "release":
                return self._release()
            if not self.sees:
                # dVRK without perception: correct and complete at the current pose.
                if peg is None:
                    raise ValueError("on the dVRK a subtask needs the target peg id")
                corr = self._correct(kind, PEGS_MM[int(peg)], abort)
                if corr["status"] == "terminated":
                    (self.coarse.complete_pick if kind == "pick" else self.coarse.complete_place)()
                return {"status": corr["status"], "correction": corr}
            if kind == "pick":
                return self._pick(int(block), abort)  # type: ignore[arg-type]
            return self._place(int(peg), abort)  # type: ignore[arg-type]

        return self._job(abort, kind, go)

    def _release(self) -> dict:
        """Open the jaws where the tool is (the operator's answer to an unknown belief)."""
        was = self.jaws.view()
        self.robot.set_jaw(True)
        self.coarse.wait_idle()
        self.jaws = EMPTY if self.sees else UNTRACKED
        return {"status": "done", "released": was}

    def _pick(self, block: int, abort: threading.Event) -> dict:
        try:
            seen = self.perceive_fn().blocks
        except PerceptionError as e:
            return {"status": "stopped", "reason": f"perception refused a frame: {e}"}
        b = next((b for b in seen if b.block_id == block), None)
        if b is None or b.peg_id is None:
            raise ValueError(f"block {block} is not seen on a peg")
        try:
            sub, plan = pick(
                self.coarse, self.perceive_fn, self.referee, b.block_id, b.peg_id,
                self._corrector(abort),
            )  # fmt: skip
        except PerceptionError as e:
            self.jaws = self._after_stop("pick", self.jaws)
            return {"status": "stopped", "reason": f"perception refused a frame: {e}"}
        if sub.success and plan is not None:
            self.jaws = Jaws("holding", plan)
        elif self.gate.closed_last:
            self.jaws = _unknown("a pick ended with its jaws closed but no block seen held")
        else:
            self.jaws = EMPTY
        return {"status": "done", "success": sub.success, "correction": sub.correction}

    def _place(self, peg: int, abort: threading.Event) -> dict:
        held = self.jaws.plan
        if held is None:
            raise SubtaskRefused("place needs a block in the jaws: run a pick first")
        try:
            sub = place(
                self.coarse, self.perceive_fn, self.referee, held, peg, self._corrector(abort)
            )
        except PerceptionError as e:  # refused before the drop: the block stays held
            if True in self.gate.jaw_log:
                self.jaws = EMPTY
            return {"status": "stopped", "reason": f"perception refused a frame: {e}"}
        # the jaws opened: the block is off them (on the peg or not); else the place held
        # before its drop and the block is still where the pick put it
        self.jaws = EMPTY if True in self.gate.jaw_log else Jaws("holding", held)
        return {"status": "done", "success": sub.success, "correction": sub.correction}

    def jaws_unknown(self, why: str) -> None:
        """The daemon knows something the session cannot see (it was stopped mid-job last
        time): what the jaws hold is unknown until a release."""
        self.jaws = _unknown(why)

    def abort(self) -> None:
        """Hold now, from the caller's thread (the job's thread may be blocked); the gate
        refuses the job's motion from here on."""
        self.robot.hold()

    def status(self) -> dict:
        p = self.robot.commanded_pose()
        return {
            "backend": self.backend,
            "model": str(getattr(self.policy, "path", "")),
            "members": getattr(self.policy, "members", None),
            "commanded_pose": {"x": p.x, "y": p.y, "roll": p.roll},
            "busy": bool(self.robot.is_busy()),
            "jaws": self.jaws.view(),
            "on_uncertain": self.servo.cfg.on_uncertain,
            "last": self.last,
        }

    def metrics(self) -> dict:
        return {"counts": dict(self.counts), "timing": self.timer.summary()}

    def close(self) -> None:
        self.gate.revoke()
        self.robot.hold()
        for what in (self.gate.robot, self.camera):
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
    if cfg.backend == "sim-dvrk":
        return sim_dvrk_session(cfg, policy)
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


def sim_dvrk_session(cfg: SessionConfig, policy: Any) -> RobotSession:
    """A rehearsal of a robot session without the robot: the dVRK adapter talking crtk to the
    fake dVRK wired to the simulator (``deploy.rig.sim_dvrk``; its frame map 1.5 mm off, as a
    touch-registered one is), an RGB-D camera, and a camera registration run first on it (a
    4 x 3 grid, about a minute of simulated arm time); then the dVRK session on top, as on the
    robot PC. Everything runs on simulated time."""
    import tempfile

    from deploy.rig.register import RegistrationConfig, register, sim_dvrk_rig_for
    from deploy.rig.sim_dvrk import sim_dvrk_rig
    from deploy.vision.rgbd import RgbdHeightCamera

    rig = sim_dvrk_rig(cfg.instrument, seed=cfg.sim_seed, frame_error_mm=(1.5, -1.0), fiducial=True)
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "registration.toml"
        reg_cfg = RegistrationConfig(
            backend="dvrk", out=out, nx=4, ny=3, approaches=2, speed_mm_s=30.0
        )
        register(reg_cfg, rig=sim_dvrk_rig_for(rig))
        reg = load_registration(out)
    rig.world.renderer.fiducial = None  # the ball comes off the shaft before the trials
    log.info("sim-dvrk: registered, rms %.3f mm (3-D %s)", reg.rms_mm, reg.rms_3d_mm)
    camera = RgbdHeightCamera(rig.camera, reg.robot_to_px)
    return dvrk_session(rig.robot, camera, rig.clock, policy, reg, cfg.servo_config())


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
