"""What ``deploy.trials.eval`` plugs into the trial runner for each policy.

- ``make_ivs_corrector``: IVS, the ensemble's visual servo between approach and completion;
- ``make_compensator``: CAL, the calibration model's compensator on the approach targets.

UNCAL needs neither.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np

from deploy.policy.cal import CalCompensator, CalibrationModel, CompensatorConfig
from deploy.policy.onnx_policy import OnnxEnsemble
from deploy.policy.servo import ServoConfig, VisualServo
from deploy.trials.config import EvalConfig
from deploy.trials.trial import Corrector

if TYPE_CHECKING:
    from deploy.rig.sim import SimSession

log = logging.getLogger(__name__)

_SERVO_KEYS = set(ServoConfig.__dataclass_fields__)
#: The servo's read and query deadlines in the simulator (s, wall clock). Its camera and policy
#: are in-process and deterministic, so a deadline only has to catch a hang; at the robot's
#: defaults (0.3 s, 0.5 s) a stall of a loaded machine could end a correction that the
#: simulated clock never saw take any time, and the results would depend on the machine.
SIM_CALL_TIMEOUT_S = 10.0


def make_ivs_corrector(cfg: EvalConfig, session: SimSession) -> Corrector:
    """A trial-runner corrector that runs the ensemble's visual servo on ``session``.

    ``cfg`` is an ``EvalConfig``: model path, ensemble size, and ``extra`` overrides
    (omega, kappa and any ``ServoConfig`` field).
    """
    extra = dict(cfg.extra or {})
    policy = OnnxEnsemble(
        cfg.model,
        members=cfg.ensemble_size,
        threads=int(extra.pop("threads", 1)),
        omega=extra.pop("omega", None),
        kappa=extra.pop("kappa", None),
    )
    servo_over = {k: v for k, v in extra.items() if k in _SERVO_KEYS}
    servo_over.setdefault("on_uncertain", cfg.on_uncertain)
    servo_over.setdefault("uncertain_ticks", cfg.uncertain_ticks)
    servo_over.setdefault("read_timeout_s", SIM_CALL_TIMEOUT_S)
    servo_over.setdefault("query_timeout_s", SIM_CALL_TIMEOUT_S)
    servo = VisualServo(
        policy, clock=session.clock, cfg=ServoConfig(record_trace=False, **servo_over)
    )
    if servo.cfg.on_uncertain != "ignore" and not policy.has_uncertainty:
        log.warning("%s carries no uncertainty thresholds: no safety signal", cfg.model)
    servo.check(session.camera.read().rgb.shape)  # the frame contract of every correction

    def corrector(kind: str, peg: int, peg_xy: np.ndarray) -> dict:
        center_px = session.camera.world_to_pixel(np.asarray(peg_xy, dtype=float))
        res = servo.correct(session.robot, session.camera, center_px, kind)
        d = res.to_dict()
        return {
            "status": d["status"],
            "updates": d["updates"],
            "time_s": d["time_s"],
            "distance_mm": d["distance_mm"],
            "faults": d["faults"],
            "error": d["error"],
            "cycle_p50_ms": d["timing"]["cycle"]["p50_ms"],
            "latency_p50_ms": d["timing"]["capture_to_command"]["p50_ms"],
            "latency_p99_ms": d["timing"]["capture_to_command"]["p99_ms"],
            "latency_max_ms": d["timing"]["capture_to_command"]["max_ms"],
            "latency_n": d["timing"]["capture_to_command"]["n"],
            "uncertain": d["uncertain"],
            "uncertain_count": d["uncertain_count"],
            "queries": d["queries"],
            "max_disagreement": d["max_disagreement"],
            "max_ood": d["max_ood"],
            "reapproach_moves": d["reapproach_moves"],
            "reapproach_distance_mm": d["reapproach_distance_mm"],
            "seen_error_mm": d["seen_error_mm"],
        }

    return corrector


def make_compensator(cfg: EvalConfig, session: SimSession) -> CalCompensator:
    """The compensator of ``cfg.calibration`` on ``session``'s robot."""
    extra = cfg.extra or {}
    ccfg = CompensatorConfig(
        alpha=float(extra.get("alpha", 0.5)), iterations=int(extra.get("iterations", 3))
    )
    return CalCompensator(CalibrationModel(cfg.calibration), session.robot.commanded_pose(), ccfg)
