"""The dVRK as a collection backend: records only, never commands the arm.

The surgeon console's own teleoperation moves the PSM; this backend reads the camera and the
PSM pose through crtk at the recording rate: ``measured_cp`` (forward kinematics from the
encoders) as ``encoder_xy`` / ``roll``, ``setpoint_cp`` as ``setpoint_xy``, and the jaw angle.
The trial's scene is set up by hand: the backend says what to set up and the operator
(`collect.operators.ConsoleRecorder`) starts recording with a key.

The connection (crtk import, ral, psm) and the robot-frame mapping (board mm <-> PSM metres) are
the deploy package's one dVRK connection (`deploy.robot.dvrk_connection`), so recorded demonstrations
and the deployed servo share one frame convention. crtk, dvrk and PyKDL are imported only when
`DvrkBackend.connect` runs without injected modules (tests inject `deploy.robot.fake_dvrk.FakeDvrk`).
"""

from __future__ import annotations

import logging
import math
import socket
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from collect.protocol import Scene, Trial, camera_attrs
from deploy.core.clock import WallClock
from deploy.core.interfaces import Camera, Clock, Pose
from deploy.core.kit import PEGS_MM
from deploy.robot.dvrk_connection import DvrkConfig, DvrkConnection, crtk_value

log = logging.getLogger(__name__)


def _default_dvrk() -> DvrkConfig:
    return DvrkConfig(node_name="ivs_collect", home_on_connect=False)


@dataclass(frozen=True)
class DvrkRecorderConfig:
    """What the dVRK recorder reads and how it labels the store."""

    instrument: str = "dvrk-PSM1"  # instrument id written into every episode
    fps: float = 5.0
    dvrk: DvrkConfig = field(default_factory=_default_dvrk)  # arm, frame mapping
    jaw_open_above_rad: float = math.radians(20.0)  # jaw angle above which the jaws count as open
    pegs_mm: tuple[tuple[float, float], ...] = tuple(map(tuple, PEGS_MM.tolist()))


class DvrkBackend:
    """`collect.protocol.Backend` over a dVRK PSM (read-only) and a camera.

    Args:
        cfg: recorder settings.
        camera: a ``deploy.core.interfaces.Camera`` (e.g. ``deploy.vision.camera.RosImageCamera``) whose
            ``world_to_pixel`` is registered to the board.
        modules: object with ``crtk``, ``dvrk``, ``PyKDL`` (a fake); None imports the real ones.
        clock: ``now()`` / ``sleep_until(t)``; wall time by default.
    """

    name = "dvrk"

    def __init__(
        self,
        cfg: DvrkRecorderConfig,
        camera: Camera,
        modules: Any = None,
        clock: Clock | None = None,
    ) -> None:
        self.cfg = cfg
        self.instrument = cfg.instrument
        self.camera = camera
        self._modules = modules
        self.clock = clock or WallClock()
        self.psm: Any = None
        self.ral: Any = None
        self._link: DvrkConnection | None = None

    def connect(self) -> None:
        """Connect to the console and check the arm answers. Does not enable, home or move it."""
        self._link = DvrkConnection(self.cfg.dvrk, self._modules)
        self._link.connect()
        self.ral, self.psm = self._link.ral, self._link.psm
        pose = self._pose(self.psm.measured_cp())
        log.info(
            "recording from %s at (%.1f, %.1f) mm, roll %.2f",
            self.cfg.dvrk.arm, pose.x, pose.y, pose.roll,
        )  # fmt: skip

    def disconnect(self) -> None:
        if self._link is not None:
            self._link.disconnect()
        self.psm = None

    def __enter__(self) -> DvrkBackend:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    def _pose(self, result: Any) -> Pose:
        assert self._link is not None, "connect() first"
        return self._link.pose(result)[0]

    # -- Backend protocol --

    def store_attrs(self) -> dict[str, Any]:
        rgb = self.camera.read().rgb
        affine = np.asarray(getattr(getattr(self.camera, "cfg", None), "affine", None), float)
        if affine.shape != (2, 3):  # any camera with world_to_pixel: recover its affine
            base = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
            uv = np.asarray(self.camera.world_to_pixel(base), float)
            affine = np.column_stack([uv[1] - uv[0], uv[2] - uv[0], uv[0]])
        return {
            "fps": self.cfg.fps,
            "camera": camera_attrs(rgb.shape[1], rgb.shape[0], affine, type(self.camera).__name__),
            "producer": {
                "backend": "dvrk",
                "arm": self.cfg.dvrk.arm,
                "host": socket.gethostname(),
                "frame_mapping": {
                    "origin_m": list(self.cfg.dvrk.origin_m),
                    "axes": [list(r) for r in self.cfg.dvrk.axes],
                },
            },
        }

    def stage(self, trial: Trial) -> Scene:
        peg_xy = np.asarray(self.cfg.pegs_mm[trial.peg], dtype=float)
        uv = np.asarray(self.camera.world_to_pixel(peg_xy), dtype=float)
        if trial.subtask == "pick":
            what = f"put a block on peg {trial.peg}, blocks on 2-5 neighbouring pegs; "
            what += "bring the open jaws within 5 mm of a grasp point"
        else:
            what = f"hold a block in the jaws, clear peg {trial.peg}, blocks on 2-5 neighbours; "
            what += "bring the block within 5 mm above the peg"
        return Scene(trial, (float(uv[0]), float(uv[1])), what + "; then press space to record")

    def now(self) -> float:
        return float(self.clock.now())

    def advance(self, t: float) -> None:
        self.clock.sleep_until(t)

    def pause(self, paused: bool) -> None:
        pass  # the arm is the surgeon's: nothing to stop

    def frame(self) -> dict[str, Any]:
        f = self.camera.read()
        enc = self._pose(self.psm.measured_cp())
        sp = self._pose(self.psm.setpoint_cp())
        jaw = float(np.asarray(crtk_value(self.psm.jaw.measured_js())).reshape(-1)[0])
        return {
            "rgb": f.rgb,
            "encoder_xy": (enc.x, enc.y),
            "roll": enc.roll,
            "jaw_open": int(jaw > self.cfg.jaw_open_above_rad),
            "t": float(f.t),
            "setpoint_xy": (sp.x, sp.y),
        }
