"""The daemon's session: one loaded model and one connected backend (simulator or dVRK).

``build_session(args)`` is what ``ivs-deploy serve`` calls. A session runs one motion job at a
time (the daemon serialises them); every wait goes through an abortable clock, so an abort stops
a coarse motion as well as a correction within one control tick, and the robot holds.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from typing import Any

import numpy as np

from .coarse import PEGS_MM, CoarseConfig, CoarsePolicy, PickPlan
from .servo import ServoConfig, VisualServo
from .timing import CycleTimer
from .trial import pick, place, run_trial, summarize

log = logging.getLogger(__name__)


class Aborted(RuntimeError):
    """The current job was aborted; the robot holds."""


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
    def run_trial(self, *, seed: int, abort: threading.Event) -> dict:
        if self.world is None:
            raise ValueError("full trials need the simulator backend (perception and referee)")

        def go() -> dict:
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
            return {"status": "done", "summary": s}

        return self._job(abort, go)

    def run_subtask(
        self, *, kind: str, peg: int | None, block: int | None, abort: threading.Event
    ) -> dict:
        def go() -> dict:
            self.counts["subtasks"] += 1
            if self.world is None:
                # dVRK: no block localisation here; correct and complete at the current pose.
                if peg is None:
                    raise ValueError("on the dVRK a subtask needs the target peg id")
                corr = self._correct(kind, PEGS_MM[int(peg)], abort)
                if corr["status"] == "terminated":
                    (self.coarse.complete_pick if kind == "pick" else self.coarse.complete_place)()
                return {"status": corr["status"], "correction": corr}
            corrector = self._corrector(abort)
            if kind == "pick":
                if block is None:
                    raise ValueError("pick needs a block id")
                b = next((b for b in self.perceive_fn().blocks if b.block_id == int(block)), None)
                if b is None or b.peg_id is None:
                    raise ValueError(f"block {block} is not on a peg")
                sub, plan = pick(
                    self.coarse, self.perceive_fn, self.referee, b.block_id, b.peg_id, corrector
                )
                self._held = plan if sub.success else None
                return {"status": "done", "success": sub.success, "correction": sub.correction}
            if self._held is None:
                raise ValueError("place needs a block in the jaws: run a pick first")
            if peg is None:
                raise ValueError("place needs a peg id")
            sub = place(
                self.coarse, self.perceive_fn, self.referee, self._held, int(peg), corrector
            )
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
        try:
            self.robot.disconnect()
        except Exception as e:  # pragma: no cover - best effort at shutdown
            log.warning("disconnect failed: %s", e)


def build_session(args: argparse.Namespace) -> RobotSession:
    """``ivs-deploy serve``: load the model once (warm), connect the backend."""
    from .onnx_policy import OnnxEnsemble

    policy = OnnxEnsemble(
        args.model,
        members=args.ensemble_size,
        threads=args.threads,
        omega=args.omega,
        kappa=args.kappa,
    )
    if args.backend == "sim":
        from .sim_backend import SimSession

        s = SimSession.make(args.instrument, args.sim_seed, render=True)
        return RobotSession(
            "sim",
            s.robot,
            s.camera,
            s.clock,
            policy,
            perceive=s.perceive,
            referee=s.referee,
            world=s.world,
            realtime=bool(getattr(args, "realtime", False)),
        )
    from .clock import WallClock
    from .dvrk import hardware_from_args

    clock = WallClock()
    robot, camera = hardware_from_args(args, clock)
    robot.connect()
    return RobotSession("dvrk", robot, camera, clock, policy)
