"""The simulator as a deploy backend (imports ``sim2d`` only when chosen)."""

from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from deploy.core.interfaces import Camera, Clock, Frame, Robot
from deploy.vision.camera import MappedCamera

SIM_INSTALL_HINT = "the sim backend needs the simulator: pip install '.[sim]' (from a checkout)"


def _sim2d() -> Any:
    """The simulator package, imported only when the sim backend is chosen."""
    if importlib.util.find_spec("sim2d") is None:  # pragma: no cover - depends on the install
        raise ImportError(SIM_INSTALL_HINT)
    import sim2d

    return sim2d


class SimColourCamera:
    """The simulated camera read for colour only (no height image rendered): what the visual
    servo needs, as a 2-D capture is on a real RGB-D camera. Frames are the same as
    ``world.camera.read()``'s colour, frame for frame."""

    def __init__(self, world: Any) -> None:
        self.world = world
        self._last: Frame | None = None

    def read(self) -> Frame:
        w = self.world
        seq = int(math.floor(w.t * w.config.camera_fps + 1e-9))
        if self._last is None or self._last.seq != seq:
            self._last = Frame(w.render(), seq / w.config.camera_fps, seq)
        return self._last

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        return self.world.camera.world_to_pixel(xy)

    @property
    def affine(self) -> np.ndarray:
        return self.world.camera.affine

    @property
    def shape(self) -> tuple[int, int]:
        return self.world.camera.shape


class SimReferee:
    """Decides pick and place success from the simulator's ground truth."""

    def __init__(self, judge) -> None:
        self.judge = judge

    def pick_succeeded(self, block_id: int) -> bool:
        return self.judge.held_block() == block_id

    def place_succeeded(self, block_id: int, peg_id: int) -> bool:
        b = self.judge.block(block_id)
        return b.state == "on_peg" and b.peg_id == peg_id


@dataclass
class SimSession:
    """A world plus the pieces a trial needs, built from an instrument name or path."""

    world: Any  # sim2d.PegWorld (deploy does not import sim2d at module level)
    robot: Robot
    camera: Camera
    clock: Clock
    referee: SimReferee
    vision: Any = None  # deploy.vision.perception.VisionPerceiver when perception is "vision"

    @classmethod
    def make(
        cls,
        instrument: str,
        seed: int,
        render: bool = True,
        perception: str = "truth",
        camera: str | None = None,
        prior: Any = None,
    ) -> SimSession:
        """``perception``: "truth" (the judge's poses plus noise) or
        "vision" (``deploy.vision.perception`` on RGB-D frames through the camera profile ``camera``,
        knowing only the nominal mapping, or the board->pixel ``prior`` of a registration).
        A ``prior`` also centres the servo's crops (``session.camera.world_to_pixel``) in place
        of the nominal mapping: in the simulator the board frame is the robot frame."""
        if perception not in ("truth", "vision"):
            raise ValueError(f"perception must be 'truth' or 'vision', got {perception!r}")
        s = _sim2d()
        vision = perception == "vision"
        w = s.PegWorld(instrument, seed=seed, render=render or vision, camera=camera, depth=vision)
        camera_ = SimColourCamera(w) if vision else w.camera  # the servo needs colour only
        camera_ = camera_ if prior is None else MappedCamera(camera_, prior)
        session = cls(w, w.robot, camera_, w.clock, SimReferee(w.judge))
        if vision:
            from deploy.vision.perception import VisionPerceiver

            period = 1.0 / w.config.camera_fps
            session.vision = VisionPerceiver(
                w.camera,
                w.camera.affine if prior is None else prior,
                w.clock,
                period_s=period,
            )
        return session

    def perceive(self):
        return self.vision() if self.vision is not None else self.world.perceive()
