"""The calibrated baseline at run time: a recurrent tip model (ONNX) inverted iteratively.

q <- q + alpha (target - predicted_tip(history + [q])), a few iterations (Hwang et al. 2020),
where ``history`` is the window of waypoints this compensator commanded before. The model is
the median of a small ensemble. onnxruntime only; no torch.
"""

from __future__ import annotations

import json
import logging
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deploy.core.interfaces import Pose

log = logging.getLogger(__name__)

FORMAT = "ivs-calibration-model"
FORMAT_VERSION = 1


class CalibrationModel:
    """The exported tip model: ``predict(history (W, 3)) -> tip xy (2,)``."""

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        import onnxruntime as ort

        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"calibration model {p}: no such file")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        self.session = ort.InferenceSession(
            str(p), sess_options=opts, providers=["CPUExecutionProvider"]
        )
        raw = self.session.get_modelmeta().custom_metadata_map.get("ivs_cal")
        if raw is None:
            raise ValueError(f"calibration model {p}: no 'ivs_cal' metadata (not from ivs-train)")
        meta = json.loads(raw)
        if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"calibration model {p}: format {meta.get('format')} "
                f"v{meta.get('format_version')}, expected {FORMAT} v{FORMAT_VERSION}"
            )
        self.meta = meta
        self.window = int(meta["window"])
        self.instrument = meta.get("instrument")

    def predict(self, history: np.ndarray) -> np.ndarray:
        h = np.asarray(history, dtype=np.float32).reshape(1, self.window, 3)
        out = self.session.run(["tip"], {"history": h})[0]  # (K, 1, 2)
        tip = np.median(out[:, 0, :], axis=0)
        if not np.all(np.isfinite(tip)):
            raise ValueError("calibration model returned a non-finite prediction")
        return tip


@dataclass(frozen=True)
class CompensatorConfig:
    alpha: float = 0.5  # step of the fixed-point iteration
    iterations: int = 3  # Hwang et al. used 3
    max_correction_mm: float = 8.0  # never shift a command farther than this from its target


class CalCompensator:
    """Maps a desired tip pose to the command that the model says puts the tip there."""

    def __init__(
        self, model: CalibrationModel, start: Pose, cfg: CompensatorConfig | None = None
    ) -> None:
        self.model = model
        self.cfg = cfg or CompensatorConfig()
        w = model.window
        self.history: deque[np.ndarray] = deque(
            [np.array([start.x, start.y, start.roll])] * (w - 1), maxlen=w - 1
        )

    def __call__(self, target: Pose) -> Pose:
        goal = np.array([target.x, target.y])
        q = goal.copy()
        past = np.stack(list(self.history))
        for _ in range(self.cfg.iterations):
            hist = np.vstack([past, [q[0], q[1], target.roll]])
            q = q + self.cfg.alpha * (goal - self.model.predict(hist))
        shift = q - goal
        n = float(np.linalg.norm(shift))
        if n > self.cfg.max_correction_mm:
            q = goal + shift * (self.cfg.max_correction_mm / n)
        self.history.append(np.array([q[0], q[1], target.roll]))
        return Pose(float(q[0]), float(q[1]), target.roll)
