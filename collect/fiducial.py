"""Calibration data for the CAL baseline: commanded poses and tracked tip positions.

The lab recorded about 1800 samples of random motion with the true tip position from fiducials
(Hwang et al. 2020, 31 min). Here the simulator's judge plays the fiducial tracker. The motion is
a random walk of waypoints across the workspace, short and long moves in every direction and
with varied roll, so that a model over a short window of commands can learn the dead band, the
lag and the static effects. Saved as ``.npz`` (no pickle): ``cmd`` (N, 3) x, y, roll of each
commanded waypoint in order, ``tip`` (N, 2) the tracked tip after the move settled, and
``meta`` (a JSON string).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from deploy.core.files import replace_into

FORMAT = "ivs-calibration"
VERSION = 1


@dataclass(frozen=True)
class FiducialConfig:
    """One calibration recording."""

    instrument: str = "A"  # profile name or TOML path
    samples: int = 1800  # waypoints (the paper's budget)
    seed: int = 0
    x_range: tuple[float, float] = (2.0, 99.0)  # mm, the board with a margin
    y_range: tuple[float, float] = (2.0, 61.0)
    short_fraction: float = 0.5  # share of short moves (0.5-6 mm), like corrections and nudges
    roll_range: tuple[float, float] = (-math.pi / 3, math.pi / 3)
    speed_mm_s: float = 15.0
    settle_s: float = 0.3  # wait after each move before the tracker reads the tip


def record(cfg: FiducialConfig, progress: bool = True) -> dict[str, np.ndarray]:
    """Drive the simulated arm through random waypoints and track the true tip."""
    from sim2d import PegWorld, Pose

    world = PegWorld(cfg.instrument, seed=cfg.seed, render=False)
    world.stage.set_blocks({})  # an empty board
    rng = np.random.default_rng(cfg.seed)
    cmd = np.zeros((cfg.samples, 3))
    tip = np.zeros((cfg.samples, 2))
    pos = np.array(world.robot.commanded_pose().xy())
    roll = 0.0
    it = range(cfg.samples)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"calibration {Path(cfg.instrument).stem}", unit="pt")
    for i in it:
        if rng.random() < cfg.short_fraction:
            ang, d = rng.uniform(0, 2 * math.pi), rng.uniform(0.5, 6.0)
            target = pos + d * np.array([math.cos(ang), math.sin(ang)])
        else:
            target = np.array([rng.uniform(*cfg.x_range), rng.uniform(*cfg.y_range)])
            roll = float(rng.uniform(*cfg.roll_range))
        target = np.clip(target, [cfg.x_range[0], cfg.y_range[0]], [cfg.x_range[1], cfg.y_range[1]])
        applied = world.robot.move_to(
            Pose(float(target[0]), float(target[1]), roll), cfg.speed_mm_s
        )
        while world.robot.is_busy():
            world.clock.sleep(0.02)
        world.clock.sleep(cfg.settle_s)
        pos = np.array([applied.x, applied.y])
        cmd[i] = (applied.x, applied.y, applied.roll)
        tip[i] = world.judge.tip_pose().xy()
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "config": asdict(cfg),
        "instrument": world.profile.name,
        "sim_time_s": world.t,
    }
    return {"cmd": cmd, "tip": tip, "meta": np.array(json.dumps(meta))}


def save(data: dict[str, np.ndarray], path: str | Path) -> Path:
    """Atomic write of a calibration recording."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp.npz")
    np.savez_compressed(tmp, **data)
    replace_into(tmp, p)
    return p


def load(path: str | Path) -> dict[str, np.ndarray]:
    """Load and validate a calibration recording (no pickle)."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise ValueError(f"{p}: not a readable calibration file ({e})") from e
    for key in ("cmd", "tip", "meta"):
        if key not in data:
            raise ValueError(f"{p}: missing array {key!r}")
    meta = json.loads(str(data["meta"]))
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise ValueError(
            f"{p}: format {meta.get('format')} v{meta.get('version')}, expected {FORMAT} v{VERSION}"
        )
    if data["cmd"].shape[1:] != (3,) or data["tip"].shape != (len(data["cmd"]), 2):
        raise ValueError(
            f"{p}: cmd must be (N, 3) and tip (N, 2), got "
            f"{data['cmd'].shape} and {data['tip'].shape}"
        )
    if not (np.isfinite(data["cmd"]).all() and np.isfinite(data["tip"]).all()):
        raise ValueError(f"{p}: non-finite values")
    return data
