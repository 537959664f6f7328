"""The peg-transfer world: board, blocks and a cable-driven instrument, stepped at fixed rate.

Three faces, kept apart on purpose:

- ``world.robot``, ``world.camera``, ``world.clock``, ``world.perceive()``: what a policy may use,
  shaped like a real robot (encoder pose, commanded pose, RGB frames, noisy block/peg poses).
- ``world.judge``: ground truth (true tip, block states) for scoring and scripted supervisors.
- ``world.stage``: scene setup for data collection and tests (teleport the tool, place blocks).

Everything random is drawn from generators seeded by ``reset(seed)``, one stream per concern,
so the same seed gives bit-identical frames and outcomes.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from . import geometry as g
from .camera_profile import CameraProfile, load_camera_profile
from .depth import HeightRenderer
from .instrument import PHYSICS_HZ, Instrument
from .profile import InstrumentProfile, load_profile
from .render import CameraModel, Look, Renderer

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Pose:
    """Planar tool pose: mm and rad, robot base frame (= board frame)."""

    x: float
    y: float
    roll: float = 0.0

    def xy(self) -> np.ndarray:
        return np.array([self.x, self.y], dtype=float)


@dataclass(frozen=True)
class Frame:
    rgb: np.ndarray
    t: float
    seq: int
    height: np.ndarray | None = None  # (H, W) float32 mm above the board, NaN = no return


@dataclass(frozen=True)
class SimConfig:
    """Motion and sensing parameters of the simulated robot (not instrument-specific)."""

    speed_mm_s: float = 15.0  # default mean Cartesian speed of a move
    max_speed_mm_s: float = 60.0  # fastest move a caller may ask for
    roll_speed_rad_s: float = 2.5  # mean roll speed
    z_time_s: float = 0.45  # time to descend to grasp height or rise to travel height
    jaw_time_s: float = 0.30  # time to open or close the jaws
    workspace_mm: tuple[float, float, float, float] = (-8.0, 109.4, -8.0, 80.0)  # x0 x1 y0 y1
    roll_limit_rad: float = math.pi  # |roll| allowed
    home: tuple[float, float, float] = (50.7, 72.0, 0.0)  # tool start pose, above the board
    encoder_resolution_mm: float = 0.01  # quantisation of the encoder pose
    perception_sigma_mm: float = 0.25  # std of the RGBD localisation of pegs and blocks
    perception_yaw_sigma_deg: float = 1.5
    camera_fps: float = 30.0


@dataclass
class BlockState:
    """Ground truth of one block."""

    block_id: int
    x: float
    y: float
    yaw: float
    state: str  # "on_peg" | "in_jaws" | "on_peg_top" | "on_board"
    peg_id: int | None


@dataclass(frozen=True)
class BlockObs:
    """A perceived block (noisy), as the RGBD localisation reports it."""

    block_id: int
    peg_id: int | None
    x: float
    y: float
    yaw: float


@dataclass(frozen=True)
class Perception:
    pegs: np.ndarray  # (12, 2) mm
    blocks: list[BlockObs]


@dataclass
class _Grip:
    block_id: int
    rel: np.ndarray  # block centre - tip, in the tool frame at roll 0
    yaw_rel: float  # block yaw - tool roll


@dataclass
class _Actuator:
    """A discrete actuator (height or jaw) that moves between 0 and 1 in a fixed time."""

    value: float
    target: float
    rate: float  # per second

    def step(self, dt: float) -> bool:
        """Advance; True if it just arrived."""
        if self.value == self.target:
            return False
        d = self.target - self.value
        move = math.copysign(min(abs(d), self.rate * dt), d)
        self.value += move
        if abs(self.target - self.value) < 1e-9:
            self.value = self.target
            return True
        return False

    def busy(self) -> bool:
        return self.value != self.target


class PegWorld:
    """The simulated FLS peg-transfer scene with one instrument."""

    def __init__(
        self,
        instrument: str | InstrumentProfile = "A",
        seed: int = 0,
        config: SimConfig | None = None,
        render: bool = True,
        camera: str | Path | CameraProfile | None = None,
        depth: bool = False,
    ) -> None:
        """``camera``: a camera profile (name, path or object; None = ``default``, the nominal
        mapping). ``depth``: frames also carry a height image (costs a few ms per frame)."""
        self.profile = load_profile(instrument)
        self.config = config or SimConfig()
        self.camera_model = CameraModel()
        self.camera_profile = load_camera_profile(camera)
        self._render_enabled = render
        self._depth_enabled = depth
        self.robot = SimRobot(self)
        self.camera = SimCamera(self)
        self.clock = SimClock(self)
        self.judge = Judge(self)
        self.stage = Stage(self)
        self.events: list[dict] = []
        self.reset(seed)

    # --- lifecycle ----------------------------------------------------------------------------
    def reset(self, seed: int, blocks: dict[int, float] | None = None) -> None:
        """New episode: fresh streams from ``seed``; tool at home; blocks on the left pegs with
        random yaw, or as given by ``blocks`` ({peg_id: yaw})."""
        self.seed = int(seed)
        ss = np.random.SeedSequence(self.seed)
        s_scene, s_noise, s_perc, s_cam = ss.spawn(4)
        self.rng_scene = np.random.default_rng(s_scene)
        self.rng_perception = np.random.default_rng(s_perc)
        self.rng_camera = np.random.default_rng(s_cam)
        self.t = 0.0
        self._step_count = 0
        self.events = []
        self.instrument = Instrument(self.profile, np.random.default_rng(s_noise), self.config.home)
        self.height = _Actuator(0.0, 0.0, 1.0 / self.config.z_time_s)  # 0 up, 1 down
        self.jaw = _Actuator(1.0, 1.0, 1.0 / self.config.jaw_time_s)  # 0 closed, 1 open
        self.grip: _Grip | None = None
        if blocks is None:
            blocks = g.random_block_yaws(self.rng_scene, g.LEFT_PEGS)
        self.blocks: list[BlockState] = []
        for i, (peg, yaw) in enumerate(sorted(blocks.items())):
            px, py = g.PEGS_MM[peg]
            self.blocks.append(BlockState(i, float(px), float(py), float(yaw), "on_peg", peg))
        self.look = Look.sample(self.rng_camera)
        cp, cam = self.camera_profile, self.camera_model
        if cp.brightness != 1.0 or cp.contrast != 1.0:
            self.look = replace(
                self.look,
                gain=self.look.gain * cp.brightness,
                contrast=self.look.contrast * cp.contrast,
            )
        mount = (
            None if cp.is_nominal_mapping() else cp.true_affine(cam.affine, (cam.width, cam.height))
        )
        self.renderer = Renderer(cam, self.look, mount) if self._render_enabled else None
        self._true_affine = (cam.affine if mount is None else mount).copy()
        self._true_affine[:, 2] += np.asarray(self.look.jitter_px)
        self.height_renderer = (
            HeightRenderer(cam, self._true_affine, cp) if self._depth_enabled else None
        )
        self.camera._invalidate()

    # --- stepping -----------------------------------------------------------------------------
    def step(self) -> None:
        """One physics step (1 / PHYSICS_HZ s)."""
        self._step_count += 1
        self.t = self._step_count / PHYSICS_HZ
        dt = 1.0 / PHYSICS_HZ
        self.instrument.step(self.t)
        self.height.step(dt)
        if self.jaw.step(dt) and self.jaw.value == 0.0:
            self._on_jaws_closed()

    def step_to(self, t: float) -> None:
        """Step the physics until simulated time reaches ``t``."""
        n = int(math.floor(t * PHYSICS_HZ + 1e-6)) - self._step_count
        for _ in range(max(0, n)):
            self.step()

    # --- grasping and dropping ----------------------------------------------------------------
    def _on_jaws_closed(self) -> None:
        if self.grip is not None or self.height.value < 1.0:
            return
        tip = self.instrument.tip_xy()
        roll = float(self.instrument.setpoint[2])
        for b in self.blocks:
            if b.state == "in_jaws":
                continue
            if np.hypot(b.x - tip[0], b.y - tip[1]) > g.BLOCK_CIRCUMRADIUS_MM + 3:
                continue
            wall = g.pick_ok(tip, roll, np.array([b.x, b.y]), b.yaw)
            if wall is not None:
                rel = g.rot(-roll) @ (np.array([b.x, b.y]) - tip)
                self.grip = _Grip(b.block_id, rel, b.yaw - roll)
                b.state, b.peg_id = "in_jaws", None
                self.events.append(
                    {"t": self.t, "event": "grasp", "block": b.block_id, "wall": wall}
                )
                return
        self.events.append({"t": self.t, "event": "grasp_missed"})

    def _release(self) -> None:
        if self.grip is None:
            return
        b = self.blocks[self.grip.block_id]
        self._update_held_block()
        peg, _ = g.nearest_peg(np.array([b.x, b.y]))
        occupied = any(o.peg_id == peg and o.block_id != b.block_id for o in self.blocks)
        outcome = g.place_outcome(np.array([b.x, b.y]), b.yaw, g.PEGS_MM[peg])
        if occupied and outcome == "on_peg":
            outcome = "on_peg_top"
        b.state = outcome
        b.peg_id = peg if outcome == "on_peg" else None
        if outcome == "on_peg":  # the peg centres the block as it slides down
            b.x, b.y = (float(v) for v in g.PEGS_MM[peg])
        self.grip = None
        self.events.append(
            {"t": self.t, "event": "drop", "block": b.block_id, "outcome": outcome, "peg": peg}
        )

    def _update_held_block(self) -> None:
        if self.grip is None:
            return
        b = self.blocks[self.grip.block_id]
        roll = float(self.instrument.setpoint[2])
        c = self.instrument.tip_xy() + g.rot(roll) @ self.grip.rel
        b.x, b.y, b.yaw = float(c[0]), float(c[1]), roll + self.grip.yaw_rel

    def block_states(self) -> list[BlockState]:
        self._update_held_block()
        return [replace(b) for b in self.blocks]

    # --- sensing ------------------------------------------------------------------------------
    def perceive(self) -> Perception:
        """Noisy peg and block poses, as the paper's RGBD localisation gives the coarse planner."""
        c, r = self.config, self.rng_perception
        pegs = g.PEGS_MM + r.normal(0, c.perception_sigma_mm, g.PEGS_MM.shape)
        obs = []
        for b in self.block_states():
            obs.append(
                BlockObs(
                    b.block_id,
                    b.peg_id,
                    b.x + float(r.normal(0, c.perception_sigma_mm)),
                    b.y + float(r.normal(0, c.perception_sigma_mm)),
                    b.yaw + math.radians(float(r.normal(0, c.perception_yaw_sigma_deg))),
                )
            )
        return Perception(pegs, obs)

    def render_height(self) -> np.ndarray:
        """The height image (H, W) float32 mm for the current state (noise drawn per frame)."""
        if self.height_renderer is None:
            raise RuntimeError("this world was made with depth=False")
        rng = np.random.default_rng([self.seed, self._step_count, 0xDE9])
        return self.height_renderer.render(**self._scene(), rng=rng)

    def render(self) -> np.ndarray:
        if self.renderer is None:
            raise RuntimeError("this world was made with render=False")
        return self.renderer.render(**self._scene(), noise_seed=self._step_count)

    def _scene(self) -> dict:
        """What a camera sees: block poses and states, the tool's true tip, height and jaw."""
        sp = self.instrument.setpoint
        tip = self.instrument.tip_xy()
        return {
            "blocks": [(b.x, b.y, b.yaw, b.state) for b in self.block_states()],
            "tip": (float(tip[0]), float(tip[1]), float(sp[2])),
            "height": self.height.value,
            "jaw": self.jaw.value,
        }


class SimClock:
    """Simulated time: sleeping steps the physics."""

    def __init__(self, world: PegWorld) -> None:
        self._w = world

    def now(self) -> float:
        return self._w.t

    def sleep_until(self, t: float) -> None:
        self._w.step_to(t)

    def sleep(self, dt: float) -> None:
        self._w.step_to(self._w.t + dt)


class SimRobot:
    """The robot-facing API: commands and encoder readings only, no ground truth."""

    def __init__(self, world: PegWorld) -> None:
        self._w = world

    def connect(self) -> None:
        pass

    def disconnect(self) -> None:
        self.hold()

    def __enter__(self) -> SimRobot:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    def clip(self, pose: Pose) -> Pose:
        x0, x1, y0, y1 = self._w.config.workspace_mm
        lim = self._w.config.roll_limit_rad
        return Pose(
            float(np.clip(pose.x, x0, x1)),
            float(np.clip(pose.y, y0, y1)),
            float(np.clip(pose.roll, -lim, lim)),
        )

    def move_to(self, pose, speed: float | None = None) -> Pose:
        """Start moving the setpoint to ``pose`` (any object with x, y, roll). Non-blocking.
        Returns the pose actually applied after clipping to the workspace."""
        vals = (float(pose.x), float(pose.y), float(getattr(pose, "roll", 0.0)))
        if not all(math.isfinite(v) for v in vals):
            log.warning("refusing non-finite move %s; holding", vals)
            self.hold()
            return self.commanded_pose()
        applied = self.clip(Pose(*vals))
        c = self._w.config
        v = c.speed_mm_s if speed is None else float(np.clip(speed, 0.1, c.max_speed_mm_s))
        self._w.instrument.move(
            (applied.x, applied.y, applied.roll), v, c.roll_speed_rad_s, self._w.t
        )
        return applied

    def set_height(self, down: bool) -> None:
        self._w.height.target = 1.0 if down else 0.0

    def set_jaw(self, open: bool) -> None:
        if open and self._w.jaw.target == 0.0:
            self._w._release()
        self._w.jaw.target = 1.0 if open else 0.0

    def hold(self) -> None:
        self._w.instrument.hold()

    def is_busy(self) -> bool:
        w = self._w
        return w.instrument.busy(w.t) or w.height.busy() or w.jaw.busy()

    def commanded_pose(self) -> Pose:
        sp = self._w.instrument.setpoint
        return Pose(float(sp[0]), float(sp[1]), float(sp[2]))

    def encoder_pose(self) -> Pose:
        sp = self._w.instrument.setpoint
        q = self._w.config.encoder_resolution_mm
        return Pose(float(np.round(sp[0] / q) * q), float(np.round(sp[1] / q) * q), float(sp[2]))

    def jaw_open(self) -> bool:
        return self._w.jaw.target == 1.0

    def is_down(self) -> bool:
        return self._w.height.target == 1.0


class SimCamera:
    """Top-down RGB camera. Frames come at ``camera_fps``; reading renders the newest one."""

    def __init__(self, world: PegWorld) -> None:
        self._w = world
        self._cache: Frame | None = None

    def _invalidate(self) -> None:
        self._cache = None

    def read(self) -> Frame:
        w = self._w
        seq = int(math.floor(w.t * w.config.camera_fps + 1e-9))
        if self._cache is None or self._cache.seq != seq:
            hmap = w.render_height() if w.height_renderer is not None else None
            self._cache = Frame(w.render(), seq / w.config.camera_fps, seq, hmap)
        return self._cache

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        return self._w.camera_model.world_to_pixel(xy)

    @property
    def affine(self) -> np.ndarray:
        """The nominal 2x3 world(mm)->pixel mapping."""
        return self._w.camera_model.affine.copy()

    @property
    def shape(self) -> tuple[int, int]:
        return self._w.camera_model.height, self._w.camera_model.width


class Judge:
    """Ground truth. For scoring, scripted supervisors and tests — never for a policy."""

    def __init__(self, world: PegWorld) -> None:
        self._w = world

    def tip_pose(self) -> Pose:
        tip = self._w.instrument.tip_xy()
        return Pose(float(tip[0]), float(tip[1]), float(self._w.instrument.setpoint[2]))

    def camera_affine(self) -> np.ndarray:
        """The camera's true 2x3 board(mm)->pixel mapping this episode (mount and jitter)."""
        return self._w._true_affine.copy()

    def tip_error(self) -> np.ndarray:
        """True tip minus encoder position (mm)."""
        return self._w.instrument.tip_xy() - self._w.instrument.setpoint[:2]

    def blocks(self) -> list[BlockState]:
        return self._w.block_states()

    def block(self, block_id: int) -> BlockState:
        return self._w.block_states()[block_id]

    def held_block(self) -> int | None:
        return None if self._w.grip is None else self._w.grip.block_id

    def events(self) -> list[dict]:
        return list(self._w.events)

    def is_down(self) -> bool:
        return self._w.height.value >= 1.0


class Stage:
    """Scene setup for data collection and tests. Not part of the robot API."""

    def __init__(self, world: PegWorld) -> None:
        self._w = world

    def set_blocks(self, blocks: dict[int, float]) -> None:
        """Replace all blocks: {peg_id: yaw}. Releases anything held."""
        w = self._w
        w.grip = None
        w.blocks = [
            BlockState(i, float(g.PEGS_MM[p][0]), float(g.PEGS_MM[p][1]), float(y), "on_peg", p)
            for i, (p, y) in enumerate(sorted(blocks.items()))
        ]

    def teleport_tool(self, pose: Pose, down: bool = False, jaw_open: bool = True) -> None:
        """Put the tool at ``pose`` at rest, with no motion history."""
        w = self._w
        w.instrument.teleport((pose.x, pose.y, pose.roll))
        w.height.value = w.height.target = 1.0 if down else 0.0
        w.jaw.value = w.jaw.target = 1.0 if jaw_open else 0.0
        w._update_held_block()

    def put_in_jaws(
        self, block_id: int, grasp_error_mm: tuple[float, float] = (0.0, 0.0), wall: int = 0
    ) -> None:
        """Close the jaws on ``block_id`` at the tool's true tip, grasped at ``wall`` with the
        given (normal, along) error, as a successful pick would leave it."""
        w = self._w
        b = w.blocks[block_id]
        roll = float(w.instrument.setpoint[2])
        normal = g.wall_normals(0.0)[wall]
        # Choose the block yaw so that the wall's jaw roll matches the tool's roll.
        _, rolls0 = g.grasp_points(0.0, 0.0, 0.0)
        yaw = roll - rolls0[wall]
        n = np.array([math.cos(normal + yaw), math.sin(normal + yaw)])
        t = np.array([-n[1], n[0]])
        tip = w.instrument.tip_xy()
        grasp_pt = tip - grasp_error_mm[0] * n - grasp_error_mm[1] * t
        centre = grasp_pt - g.GRASP_RADIUS_MM * n
        b.x, b.y, b.yaw, b.state, b.peg_id = (
            float(centre[0]),
            float(centre[1]),
            yaw,
            "in_jaws",
            None,
        )
        w.grip = _Grip(block_id, g.rot(-roll) @ (centre - tip), yaw - roll)
        w.jaw.value = w.jaw.target = 0.0

    def remove_block(self, block_id: int) -> None:
        w = self._w
        if w.grip is not None and w.grip.block_id == block_id:
            w.grip = None
        w.blocks[block_id].state = "on_board"
        w.blocks[block_id].peg_id = None
        w.blocks[block_id].x, w.blocks[block_id].y = -50.0, -50.0


__all__ = ["PegWorld", "Pose", "Frame", "SimConfig", "BlockState", "BlockObs", "Perception"]
