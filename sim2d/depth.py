"""Top-down height image of the scene, aligned pixel for pixel with the RGB frame.

What a top-down RGB-D camera gives once its depth is moved into the board frame: float32
millimetres above the board plane, NaN where the sensor returned nothing. Each pixel holds the
highest surface on its ray (board, pegs, block tops, the instrument), then per-pixel Gaussian
noise, random dropout and extra dropout on height steps (where real sensors lose returns) are
added from the camera profile. Heights of the moving parts are estimates: docs/PERCEPTION.md.
"""

from __future__ import annotations

import cv2
import numpy as np

from . import geometry as g
from .camera_profile import CameraProfile
from .render import SHAFT_DIR, SHAFT_WIDTH_MM, SUBPIX, CameraModel, tool_polygons

_SCALE = 1 << SUBPIX
TABLE_MM = -8.0  # the table around the board (board thickness, estimated)
BLOCK_TOP_MM = g.BLOCK_HEIGHT_MM  # a block resting on the board or seated on a peg
TIP_DOWN_MM = 8.0  # jaw tips at grasp height: inside the block's walls (estimated)
TIP_UP_MM = 45.0  # jaw tips at travel height: a held block clears the pegs (estimated)
HELD_TOP_ABOVE_TIP_MM = 7.0  # a held block's top above the jaw tips
TILTED_TOP_MM = g.PEG_HEIGHT_MM + 7.0  # a block resting tilted on a peg's top
SHAFT_RISE = 0.8  # shaft height gained per mm along it towards the arm's base (estimated)


def tip_height_mm(height: float) -> float:
    """Jaw tip height for the world's height actuator (0 = up, 1 = down)."""
    return TIP_DOWN_MM + (TIP_UP_MM - TIP_DOWN_MM) * (1.0 - height)


class HeightRenderer:
    """Draws height images through the mount's true (jittered) mapping ``affine``."""

    def __init__(self, cam: CameraModel, affine: np.ndarray, profile: CameraProfile) -> None:
        self.cam = cam
        self.affine = np.array(affine, dtype=float)
        self.inv = cv2.invertAffineTransform(self.affine)
        self.px_per_mm = float(np.sqrt(abs(np.linalg.det(self.affine[:, :2]))))
        self.profile = profile
        self._static_key: tuple | None = None
        self._static = self._draw_background()

    def _px(self, xy: np.ndarray) -> np.ndarray:
        uv = np.asarray(xy, dtype=float) @ self.affine[:, :2].T + self.affine[:, 2]
        return np.round(uv * _SCALE).astype(np.int32)

    def _mask(self, shape: tuple[int, int], polys=(), circles=(), holes=()) -> np.ndarray:
        m = np.zeros(shape, np.uint8)
        for p in polys:
            cv2.fillPoly(m, [self._px(p)], 1, cv2.LINE_8, SUBPIX)
        for c, r, v in [(c, r, 1) for c, r in circles] + [(c, r, 0) for c, r in holes]:
            p = self._px(c)
            rr = int(round(r * self.px_per_mm * _SCALE))
            cv2.circle(m, (int(p[0]), int(p[1])), rr, v, -1, cv2.LINE_8, SUBPIX)
        return m.view(bool)

    def _draw_background(self) -> np.ndarray:
        h, w = self.cam.height, self.cam.width
        img = np.full((h, w), TABLE_MM, np.float32)
        board = np.array(
            [[0, 0], [g.BOARD_W_MM, 0], [g.BOARD_W_MM, g.BOARD_H_MM], [0, g.BOARD_H_MM]]
        )
        img[self._mask((h, w), polys=[board])] = 0.0
        pegs = self._mask((h, w), circles=[(p, g.PEG_RADIUS_MM) for p in g.PEGS_MM])
        img[pegs] = g.PEG_HEIGHT_MM
        return img

    def _raise(self, img: np.ndarray, mask: np.ndarray, value) -> None:
        np.maximum(img, np.where(mask, value, -np.inf).astype(np.float32), out=img)

    def _block(self, img: np.ndarray, x: float, y: float, yaw: float, top: float) -> None:
        m = self._mask(
            img.shape,
            polys=[g.block_vertices(x, y, yaw)],
            holes=[(np.array([x, y]), g.BLOCK_HOLE_RADIUS_MM)],
        )
        self._raise(img, m, top)

    def clean(
        self,
        blocks: list[tuple[float, float, float, str]],
        tip: tuple[float, float, float],
        height: float,
        jaw: float,
    ) -> np.ndarray:
        """The noise-free height image (H, W) float32 mm."""
        z_tip = tip_height_mm(height)
        resting = tuple(b for b in blocks if b[3] != "in_jaws" and -20 < b[0] < 130)
        if resting != self._static_key:
            layer = self._draw_background()
            for x, y, yaw, state in resting:
                self._block(layer, x, y, yaw, TILTED_TOP_MM if state == "on_peg_top" else 15.0)
            self._static_key, self._static = resting, layer
        img = self._static.copy()
        for x, y, yaw, _ in (b for b in blocks if b[3] == "in_jaws"):
            self._block(img, x, y, yaw, z_tip + HELD_TOP_ABOVE_TIP_MM)
        tip_xy, wrist, shaft, fingers, _ = tool_polygons(*tip, jaw)
        self._raise(img, self._mask(img.shape, polys=fingers), z_tip + 1.5)
        sm = self._mask(img.shape, polys=[shaft], circles=[(wrist, SHAFT_WIDTH_MM / 2)])
        vs, us = np.nonzero(sm)
        if len(us):
            xy = np.stack([us, vs], axis=1) @ self.inv[:, :2].T + self.inv[:, 2]
            along = np.maximum((xy - tip_xy) @ SHAFT_DIR, 0.0)
            z = (z_tip + 4.0 + SHAFT_RISE * along).astype(np.float32)
            img[vs, us] = np.maximum(img[vs, us], z)
        return img

    def render(
        self,
        blocks: list[tuple[float, float, float, str]],
        tip: tuple[float, float, float],
        height: float,
        jaw: float,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """One height image (H, W) float32 mm with the profile's noise and dropout."""
        clean = self.clean(blocks, tip, height, jaw)
        p = self.profile
        img = clean + rng.standard_normal(clean.shape, dtype=np.float32) * np.float32(
            p.depth_sigma_mm
        )
        drop = rng.random(img.shape, dtype=np.float32)
        holes = drop < p.depth_dropout
        if p.edge_dropout > 0:
            k = np.ones((3, 3), np.uint8)
            step = (cv2.dilate(clean, k) - cv2.erode(clean, k)) > 2.0
            holes |= step & (drop > 1.0 - p.edge_dropout)
        img[holes] = np.nan
        return img
