"""``ivs-deploy perceive``: run the RGB-D localisation on one frame and draw what it found.

``perceive_overlay(cfg)`` takes one simulator frame (blocks on the left pegs, the tool parked
above the board's far edge), runs ``deploy.perception.perceive_frame`` with the nominal
board->pixel prior (or a registration's ``board_to_px``), and writes a PNG: the layout's pegs
(green where their blob agreed with the fit, grey where hidden) with their ids, each block's
outline and yaw, and the fit's residual. Returns what was found as a dict (mm, degrees).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from deploy import kit
from deploy.perception import perceive_frame
from deploy.registration_fit import apply_affine


@dataclass(frozen=True)
class PerceiveConfig:
    out: Path = Path("overlay.png")  # PNG to write
    camera: str | None = None  # sim camera profile (None = default)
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


def perceive_overlay(cfg: PerceiveConfig) -> dict:
    import sim2d

    world = sim2d.PegWorld(cfg.instrument, seed=cfg.seed, camera=cfg.camera, depth=True)
    world.stage.teleport_tool(sim2d.Pose(50.7, 72.0))
    frame = world.camera.read()
    prior = world.camera.affine
    if cfg.registration is not None:
        from deploy.registration import load_registration

        reg = load_registration(cfg.registration)
        if reg.board_to_px is None:
            raise ValueError(f"{cfg.registration}: no board_to_px (register with depth)")
        prior = reg.board_to_px
    obs = perceive_frame(frame.rgb, frame.height, prior)
    img = draw_overlay(frame.rgb, obs)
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
