"""The simulator as a deploy backend (imports ``sim2d`` only when chosen)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .interfaces import Camera, Clock, Robot


def _sim2d():
    try:
        import sim2d
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError(
            "the sim backend needs the simulator: pip install '.[sim]' (from a checkout)"
        ) from e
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
