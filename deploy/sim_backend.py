"""The simulator as a deploy backend (imports ``sim2d`` only when chosen)."""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from typing import Any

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

    @classmethod
    def make(cls, instrument: str, seed: int, render: bool = True) -> SimSession:
        s = _sim2d()
        w = s.PegWorld(instrument, seed=seed, render=render)
        return cls(w, w.robot, w.camera, w.clock, SimReferee(w.judge))

    def perceive(self):
        return self.world.perceive()
