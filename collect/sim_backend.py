"""The simulator as a collection backend: stages each trial with ``world.stage`` and records
camera frames and encoder poses from ``world.camera`` / ``world.robot`` (plus the true tip,
under a simulator-only name).

Scene (the paper's protocol, docs/CONTRACTS.md): the target peg, and for a pick its block; 2 to 5 of the other pegs of
the same group carry blocks at random non-overlapping yaws; for a place the block is in the jaws
with a small grasp error. The tool (at travel height, jaws across the wall it grasps or holds)
is put at a random start within ``start_radius_mm`` of the goal (for a share of the picks, across
the block on the jaws' axis instead) by a short approach move, so the cable has the history of a
real approach (lag along the motion), not the rest state of a teleport.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from collect.protocol import Scene, Trial, camera_attrs

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimStageConfig:
    """How the simulator stages a trial."""

    # The start is uniform in a disc of this radius about the goal. The paper's operator started
    # within 5 mm, where its instruments erred 2-3 mm. Instruments at 1-2x the shipped errors
    # start corrections up to 10-13 mm off, and a model that never saw such a start steers away
    # from the goal beyond the demonstrations' radius and can stop on a neighbouring wall. On
    # development seeds and ten drawn development instruments, 5 mm demonstrations held >= 97 %
    # on 6 of 10, 8 mm on 8 and 12 mm on all 10, with A, B and C unchanged (docs/WORLD.md);
    # ``--start-radius 5`` records the paper's protocol.
    start_radius_mm: float = 12.0
    # How starts spread over the disc: "area" (uniform over it) or "radius" (distance to the goal
    # uniform in [0, radius]: as many demonstrations per millimetre of distance near the goal as
    # far out, so a wide disc does not thin out the starts that teach termination).
    start_spread: str = "area"
    # True: the disc is centred where the encoders place the goal (the true start error then
    # adds the instrument's own 2-3 mm). False (default): centred on the true goal. On
    # development seeds the True variant trained a model no better on A/B/C or on drawn
    # instruments (docs/WORLD.md), so the default keeps the demos the paper describes.
    start_about_encoder_goal: bool = False
    # Share of pick demonstrations that start across the block instead of in the disc: on the
    # jaws' opening axis (the wall's inward normal), ``across_depth_mm`` in from the grasp point,
    # within ``across_spread_mm`` along the wall. An approach error along that axis carries the
    # fingers over the block to the far side of its hole, a view much like a grasp (a finger in
    # the hole, one on material) that disc starts reach too rarely: a model trained on discs only
    # voted "done" there in 9 of 12 development scenes, with a quarter of the picks started
    # across in 1, and held 18 of 18 large-error development instruments at >= 97 % against 16
    # (docs/WORLD.md). 0 records disc starts only (the reproduction's paper protocol).
    pick_across_share: float = 0.25
    across_depth_mm: tuple[float, float] = (6.0, 14.0)
    across_spread_mm: float = 2.0
    approach_mm: float = 8.0  # length of the approach move that ends at the start
    approach_speed_mm_s: float = 15.0
    settle_s: float = 0.2  # wait after the approach before recording
    neighbours: tuple[int, int] = (2, 5)  # how many other pegs of the group carry blocks
    grasp_sigma_mm: float = 0.6  # place: std of the grasp error the block hangs with
    max_roll_rad: float = math.pi / 6  # jaw roll: the wall closest to roll 0, as deploy plans it

    def __post_init__(self) -> None:
        if self.start_spread not in ("area", "radius"):
            raise ValueError(
                f"SimStageConfig.start_spread must be 'area' or 'radius', got {self.start_spread!r}"
            )
        if not (math.isfinite(self.pick_across_share) and 0 <= self.pick_across_share <= 1):
            raise ValueError(
                f"SimStageConfig.pick_across_share must be in [0, 1], got {self.pick_across_share!r}"
            )
        depth = tuple(self.across_depth_mm)
        if len(depth) != 2:
            raise ValueError(
                f"SimStageConfig.across_depth_mm must be (lo, hi), got {self.across_depth_mm!r}"
            )
        lo, hi = depth
        if not (0 <= lo <= hi and math.isfinite(hi)) or not self.across_spread_mm >= 0:
            raise ValueError(
                "SimStageConfig.across_depth_mm must be 0 <= lo <= hi and across_spread_mm >= 0, "
                f"got {self.across_depth_mm!r}, {self.across_spread_mm!r}"
            )
        if not (math.isfinite(self.start_radius_mm) and self.start_radius_mm > 0):
            raise ValueError(
                f"SimStageConfig.start_radius_mm must be positive, got {self.start_radius_mm!r}"
            )


def start_offset(rng: np.random.Generator, cfg: SimStageConfig) -> np.ndarray:
    """A demonstration's start relative to its goal (mm): a random direction, and a distance
    spread over ``[0, start_radius_mm]`` as ``cfg.start_spread`` says."""
    u = rng.uniform()
    r = cfg.start_radius_mm * (u if cfg.start_spread == "radius" else math.sqrt(u))
    a = rng.uniform(0, 2 * math.pi)
    return r * np.array([math.cos(a), math.sin(a)])


def across_offset(rng: np.random.Generator, normal: float, cfg: SimStageConfig) -> np.ndarray:
    """A start relative to a pick's goal (mm) across the block: ``across_depth_mm`` in along the
    inward normal of the wall (outward normal angle ``normal``), up to ``across_spread_mm`` along
    the wall either way."""
    depth = rng.uniform(*cfg.across_depth_mm)
    along = rng.uniform(-cfg.across_spread_mm, cfg.across_spread_mm)
    n = np.array([math.cos(normal), math.sin(normal)])
    return -depth * n + along * np.array([-n[1], n[0]])


@dataclass
class SimTruth:
    """Ground truth of a staged trial, for the scripted supervisor and for scoring."""

    subtask: str
    peg: int
    block_id: int  # the block to pick / the block held
    goal_xy: np.ndarray  # where the tracked point must go (true tip for pick, block for place)
    start_error_mm: float  # |goal - tracked point| when recording starts


class SimBackend:
    """`collect.protocol.Backend` over a ``sim2d.PegWorld``.

    ``realtime`` paces the simulation to the wall clock (for a human at the keyboard); without
    it the simulation runs as fast as it can (scripted supervisor).
    """

    name = "sim"

    def __init__(
        self,
        world: Any,
        cfg: SimStageConfig | None = None,
        *,
        realtime: bool = False,
        instrument: str | None = None,
        fps: float = 5.0,
    ) -> None:
        from sim2d import geometry  # the simulator is optional for the rest of collect

        self.g = geometry
        self.world = world
        self.cfg = cfg or SimStageConfig()
        self.realtime = realtime
        self.fps = fps
        self.instrument = instrument or str(getattr(world.profile, "name", "sim"))
        self._paused = False
        self._wall_anchor: tuple[float, float] | None = None  # (sim t, wall t)
        self.truth: SimTruth | None = None
        self.target = np.zeros(3)  # the teleop target pose (x, y, roll)

    # -- Backend protocol --

    def store_attrs(self) -> dict[str, Any]:
        w = self.world
        h, wd = w.camera.shape
        return {
            "fps": self.fps,
            "camera": camera_attrs(
                wd,
                h,
                w.camera.affine,
                "sim2d orthographic top-down",
                px_per_mm=float(w.camera_model.px_per_mm),
            ),  # fmt: skip
            "producer": {
                "backend": "sim2d",
                "instrument": self.instrument,
                "physics_hz": 500.0,
                "stage": {k: getattr(self.cfg, k) for k in self.cfg.__dataclass_fields__},
            },
        }

    def stage(self, trial: Trial) -> Scene:
        """Reset the world with the trial's seed and set the scene (see module docstring)."""
        w, g, cfg = self.world, self.g, self.cfg
        rng = np.random.default_rng([trial.seed, 7])
        group = g.LEFT_PEGS if trial.peg in g.LEFT_PEGS else g.RIGHT_PEGS
        others = [p for p in group if p != trial.peg]
        k = int(rng.integers(cfg.neighbours[0], cfg.neighbours[1] + 1))
        neighbours = sorted(rng.choice(others, size=min(k, len(others)), replace=False).tolist())
        if trial.subtask == "pick":
            yaws = g.random_block_yaws(rng, [trial.peg, *neighbours])
        else:  # the held block starts on a peg of the other group, then goes into the jaws
            carrier = (g.RIGHT_PEGS if group == g.LEFT_PEGS else g.LEFT_PEGS)[0]
            yaws = g.random_block_yaws(rng, neighbours)
            yaws[carrier] = 0.0
        w.reset(seed=trial.seed, blocks=yaws)
        pegs = sorted(yaws)
        if trial.subtask == "pick":
            block_id = pegs.index(trial.peg)
            b = w.judge.block(block_id)
            pts, rolls = g.grasp_points(b.x, b.y, b.yaw)
            wall = int(np.argmin(np.abs(rolls)))
            goal, roll = pts[wall], float(rolls[wall])
            offset = np.zeros(2)  # tracked point = true tip
            w.stage.teleport_tool(_pose(w, goal, roll), down=False, jaw_open=True)
        else:
            block_id = pegs.index(carrier)
            roll = float(rng.uniform(-cfg.max_roll_rad, cfg.max_roll_rad))
            peg_xy = np.asarray(g.PEGS_MM[trial.peg], dtype=float)
            w.stage.teleport_tool(_pose(w, peg_xy, roll), down=False, jaw_open=False)
            err = np.clip(rng.normal(0.0, cfg.grasp_sigma_mm, 2), -1.5, 1.5)
            w.stage.put_in_jaws(block_id, (float(err[0]), float(err[1])), int(rng.integers(3)))
            b = w.judge.block(block_id)
            offset = np.array([b.x, b.y]) - w.judge.tip_pose().xy()  # block centre - tip
            goal = peg_xy
        # The setpoint that would put the tracked point on the goal, at rest.
        goal_cmd = (
            np.asarray(goal - offset, dtype=float)
            if cfg.start_about_encoder_goal
            else self._setpoint_for(goal - offset, roll)
        )
        # The coin is drawn only when the share is on, so share 0 stages what it always did.
        if (
            trial.subtask == "pick"
            and cfg.pick_across_share > 0
            and rng.uniform() < cfg.pick_across_share
        ):
            start = goal_cmd + across_offset(rng, float(g.wall_normals(b.yaw)[wall]), cfg)
        else:
            start = goal_cmd + start_offset(rng, cfg)
        b_ang = rng.uniform(0, 2 * math.pi)
        pre = start - cfg.approach_mm * np.array([math.cos(b_ang), math.sin(b_ang)])
        w.stage.teleport_tool(_pose(w, pre, roll), down=False, jaw_open=trial.subtask == "pick")
        w.robot.move_to(_pose(w, start, roll), speed=cfg.approach_speed_mm_s)
        while w.robot.is_busy():
            w.clock.sleep_until(w.t + 0.05)
        w.clock.sleep_until(w.t + cfg.settle_s)
        self.target = np.array([*start, roll])
        self.truth = SimTruth(trial.subtask, trial.peg, block_id, np.asarray(goal, float), 0.0)
        self.truth.start_error_mm = float(np.linalg.norm(self.truth_error()))
        self._wall_anchor = None
        peg_px = w.camera.world_to_pixel(np.asarray(g.PEGS_MM[trial.peg], dtype=float))
        what = "pick the block on" if trial.subtask == "pick" else "place the held block on"
        return Scene(
            trial,
            (float(peg_px[0]), float(peg_px[1])),
            f"{what} peg {trial.peg} (start {self.truth.start_error_mm:.1f} mm off)",
            self.truth,
        )

    def now(self) -> float:
        return float(self.world.clock.now())

    def advance(self, t: float) -> None:
        if self.realtime:
            if self._wall_anchor is None:
                self._wall_anchor = (self.now(), time.monotonic())
            sim0, wall0 = self._wall_anchor
            delay = wall0 + (t - sim0) - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        if not self._paused:
            self.world.clock.sleep_until(t)

    def pause(self, paused: bool) -> None:
        self._paused = paused
        self._wall_anchor = None

    def frame(self) -> dict[str, Any]:
        w = self.world
        enc = w.robot.encoder_pose()
        tip = w.judge.tip_pose()
        return {
            "rgb": w.camera.read().rgb,
            "encoder_xy": (enc.x, enc.y),
            "roll": enc.roll,
            "jaw_open": int(w.robot.jaw_open()),
            "t": self.now(),
            "sim_true_tip_xy": (tip.x, tip.y),
        }

    # -- for operators --

    def truth_error(self) -> np.ndarray:
        """Goal minus the tracked point (true tip for pick, held block centre for place), mm."""
        t = self.truth
        if t is None:
            raise RuntimeError("no trial staged")
        if t.subtask == "pick":
            cur = self.world.judge.tip_pose().xy()
        else:
            b = self.world.judge.block(t.block_id)
            cur = np.array([b.x, b.y])
        return t.goal_xy - cur

    def move_by(self, dx: float, dy: float, speed: float = 8.0) -> None:
        """Move the commanded pose by (dx, dy) mm from the last target (teleop)."""
        self.target[:2] += (dx, dy)
        applied = self.world.robot.move_to(
            _pose(self.world, self.target[:2], self.target[2]), speed
        )
        self.target[:2] = (applied.x, applied.y)

    def move_from_setpoint(self, dx: float, dy: float, speed: float) -> None:
        """Aim the commanded pose at (dx, dy) mm from where the setpoint is now (re-aims a move
        in progress, as a hand on the master does)."""
        sp = self.world.robot.commanded_pose()
        self.target[:2] = (sp.x + dx, sp.y + dy)
        applied = self.world.robot.move_to(
            _pose(self.world, self.target[:2], self.target[2]), speed
        )
        self.target[:2] = (applied.x, applied.y)

    def latest_rgb(self) -> np.ndarray:
        return self.world.camera.read().rgb

    def would_succeed(self) -> bool:
        """Would the completion (grasp / release) succeed from here? Ground truth, for stats."""
        t, g, w = self.truth, self.g, self.world
        if t is None:
            return False
        if t.subtask == "pick":
            b = w.judge.block(t.block_id)
            tip = w.judge.tip_pose()
            return g.pick_ok(tip.xy(), tip.roll, np.array([b.x, b.y]), b.yaw) is not None
        b = w.judge.block(t.block_id)
        return g.place_outcome(np.array([b.x, b.y]), b.yaw, t.goal_xy) == "on_peg"

    def _setpoint_for(self, tip_goal: np.ndarray, roll: float) -> np.ndarray:
        """Setpoint whose settled tip is at ``tip_goal`` (fixed-point on the static map)."""
        w = self.world
        cmd = np.asarray(tip_goal, dtype=float).copy()
        for _ in range(3):
            w.stage.teleport_tool(_pose(w, cmd, roll), down=False, jaw_open=w.robot.jaw_open())
            cmd = cmd + (tip_goal - w.judge.tip_pose().xy())
        return cmd


def _pose(world: Any, xy: np.ndarray, roll: float) -> Any:
    from sim2d import Pose

    return Pose(float(xy[0]), float(xy[1]), float(roll))
