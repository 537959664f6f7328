"""The simulator as a deploy backend (imports ``sim2d`` only when chosen)."""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from typing import Any

from .camera import MappedCamera
from .interfaces import Camera, Clock, Robot

SIM_INSTALL_HINT = "the sim backend needs the simulator: pip install '.[sim]' (from a checkout)"


def _sim2d() -> Any:
    """The simulator package, imported only when the sim backend is chosen."""
    if importlib.util.find_spec("sim2d") is None:  # pragma: no cover - depends on the install
        raise ImportError(SIM_INSTALL_HINT)
    import sim2d

    return sim2d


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
    vision: Any = None  # deploy.perception.VisionPerceiver when perception is "vision"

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
        """``perception``: "truth" (the judge's poses plus noise, the validated default) or
        "vision" (``deploy.perception`` on RGB-D frames through the camera profile ``camera``,
        knowing only the nominal mapping, or the board->pixel ``prior`` of a registration).
        A ``prior`` also centres the servo's crops (``session.camera.world_to_pixel``) in place
        of the nominal mapping: in the simulator the board frame is the robot frame."""
        if perception not in ("truth", "vision"):
            raise ValueError(f"perception must be 'truth' or 'vision', got {perception!r}")
        s = _sim2d()
        vision = perception == "vision"
        w = s.PegWorld(instrument, seed=seed, render=render or vision, camera=camera, depth=vision)
        camera_ = w.camera if prior is None else MappedCamera(w.camera, prior)
        session = cls(w, w.robot, camera_, w.clock, SimReferee(w.judge))
        if vision:
            from .perception import VisionPerceiver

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
