"""``ivs-deploy perceive``: run the RGB-D localisation on one frame and draw what it found.

``perceive_overlay(cfg)`` takes one frame — on the simulator a rendered scene (blocks on the left
pegs, the tool parked above the board's far edge), on the dVRK one frame of the RGB-D camera —
runs ``deploy.vision.perception.perceive_frame`` with the nominal board->pixel prior (sim) or a
registration's ``board_to_px`` (required on the dVRK), and writes a PNG: the layout's pegs
(green where their blob agreed with the fit, grey where hidden) with their ids, each block's
outline and yaw, and the fit's residual. Returns what was found as a dict (mm, degrees).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from deploy.core import kit
from deploy.vision.perception import perceive_frame
from deploy.vision.registration_fit import apply_affine


@dataclass(frozen=True)
class PerceiveConfig:
    out: Path = Path("overlay.png")  # PNG to write
    backend: str = "sim"  # "sim": a rendered frame; "dvrk": one frame of the RGB-D camera
    # sim: camera profile (None = default); dvrk: the RGB-D camera spec (realsense, zivid,
    # rgbd:COLOUR,DEPTH,INFO)
    camera: str | None = None
    instrument: str = "A"  # sim instrument profile
    seed: int = 0  # sim scene seed
    registration: Path | None = None  # registration TOML whose board_to_px is the prior


def block_outline(x: float, y: float, yaw: float) -> np.ndarray:
    """The block's triangle (3, 2) mm; at yaw 0 one corner points along +y."""
    a = yaw + math.pi / 2 + np.arange(3) * 2 * math.pi / 3
    r = kit.BLOCK_CIRCUMRADIUS_MM
    return np.column_stack([x + r * np.cos(a), y + r * np.sin(a)])


def draw_overlay(rgb: np.ndarray, obs) -> np.ndarray:
    """The frame (RGB) with the observation drawn on it, through the frame's own fit."""
    img = np.ascontiguousarray(rgb).copy()
    a = obs.fit.board_to_px
    for i, peg in enumerate(obs.pegs):
        seen = i in obs.fit.pegs_seen
        u, v = (int(round(c)) for c in apply_affine(a, peg))
        cv2.circle(img, (u, v), 10, (40, 220, 60) if seen else (150, 150, 150), 2, cv2.LINE_AA)
        cv2.putText(img, str(i), (u + 12, v - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (255, 255, 255), 1, cv2.LINE_AA)  # fmt: skip
    for b in obs.blocks:
        tri = np.round(apply_affine(a, block_outline(b.x, b.y, b.yaw))).astype(np.int32)
        colour = (255, 200, 0) if not b.stale else (160, 160, 160)
        cv2.polylines(img, [tri], True, colour, 2, cv2.LINE_AA)
        u, v = (int(round(c)) for c in apply_affine(a, [b.x, b.y]))
        cv2.putText(img, f"{math.degrees(b.yaw):.1f}", (u - 16, v + 30),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)  # fmt: skip
    text = f"layout fit rms {obs.fit.residual_mm:.3f} mm, pegs {len(obs.fit.pegs_seen)}/12"
    cv2.putText(img, text, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2,
                cv2.LINE_AA)  # fmt: skip
    return img


def _sim_frame(cfg: PerceiveConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A rendered RGB-D frame of a sim scene (tool out of the way) and the nominal prior."""
    import sim2d

    world = sim2d.PegWorld(cfg.instrument, seed=cfg.seed, camera=cfg.camera, depth=True)
    world.stage.teleport_tool(sim2d.Pose(50.7, 72.0))
    frame = world.camera.read()
    return frame.rgb, frame.height, world.camera.affine


def _rgbd_frame(
    cfg: PerceiveConfig, robot_to_px: np.ndarray, reader: Any | None
) -> tuple[np.ndarray, np.ndarray]:
    """One frame of the robot's RGB-D camera as colour and height above the board."""
    from deploy.vision.rgbd import RgbdHeightCamera, open_rgbd

    if reader is None:
        reader = open_rgbd(cfg.camera or "")
    if reader is None:
        raise ValueError(
            f"perceive --backend dvrk needs an RGB-D camera (realsense, zivid or "
            f"rgbd:COLOUR,DEPTH,INFO), got --camera {cfg.camera!r}"
        )
    cam = RgbdHeightCamera(reader, np.asarray(robot_to_px))
    cam.connect()
    try:
        frame = cam.read()
    finally:
        cam.disconnect()
    return frame.rgb, frame.height


def _registration(cfg: PerceiveConfig):
    from deploy.vision.registration import load_registration

    reg = load_registration(cfg.registration)
    if reg.board_to_px is None:
        raise ValueError(f"{cfg.registration}: no board_to_px (register with depth)")
    return reg


def perceive_overlay(cfg: PerceiveConfig, reader: Any | None = None) -> dict:
    """Localise pegs and blocks in one frame and draw them on it (``cfg.out``). On the dVRK
    backend the registration is required (its board map is the prior) and ``reader`` may be
    an RGB-D reader already built (tests pass the simulator's); otherwise ``cfg.camera`` names
    one."""
    if cfg.backend == "dvrk":
        if cfg.registration is None:
            raise ValueError("perceive --backend dvrk needs --registration (ivs-deploy register)")
        reg = _registration(cfg)
        rgb, height = _rgbd_frame(cfg, reg.robot_to_px, reader)
        prior = reg.board_to_px
    elif cfg.backend == "sim":
        rgb, height, prior = _sim_frame(cfg)
        if cfg.registration is not None:
            prior = _registration(cfg).board_to_px
    else:
        raise ValueError(f"perceive: unknown backend {cfg.backend!r} (sim or dvrk)")
    obs = perceive_frame(rgb, height, prior)
    img = draw_overlay(rgb, obs)
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise OSError(f"{out}: could not write the PNG")
    return {
        "out": str(out),
        "pegs_seen": list(obs.fit.pegs_seen),
        "residual_mm": obs.fit.residual_mm,
        "board_to_px": obs.fit.board_to_px.tolist(),
        "occluded_pegs": list(obs.occluded_pegs),
        "blocks": [
            {"peg_id": b.peg_id, "x": b.x, "y": b.y, "yaw_deg": math.degrees(b.yaw)}
            for b in obs.blocks
        ],
    }
