"""Top-down RGB camera of the uniformly red scene, rendered with OpenCV.

Board, pegs and blocks share one red hue and differ only by shading, as in surgery where blood is
everywhere; the instrument is grey metal. Each episode draws a ``Look``: lighting gain, contrast,
shade, sensor noise, light direction and a few pixels of camera jitter, so a learned policy
cannot lean on one appearance. The nominal world->pixel mapping (``CameraModel.affine``) is what
the robot knows; the jitter moves the picture against it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from . import geometry as g

SUBPIX = 4  # fixed-point bits for cv2 drawing
_SCALE = 1 << SUBPIX


@dataclass(frozen=True)
class CameraModel:
    """Orthographic top-down camera. ``affine`` maps (x, y, 1) mm to (u, v) pixels."""

    px_per_mm: float = 7.5
    width: int = 832
    height: int = 544
    centre_mm: tuple[float, float] = (g.BOARD_W_MM / 2, g.BOARD_H_MM / 2)

    @property
    def affine(self) -> np.ndarray:
        s = self.px_per_mm
        cx, cy = self.centre_mm
        return np.array([[s, 0.0, self.width / 2 - s * cx], [0.0, -s, self.height / 2 + s * cy]])

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        a = self.affine
        xy = np.asarray(xy, dtype=float)
        return xy @ a[:, :2].T + a[:, 2]


@dataclass(frozen=True)
class Look:
    """Per-episode appearance."""

    gain: float  # overall light level
    contrast: float  # spread of shades around mid-grey
    shade: tuple[float, float, float]  # additive RGB shift of every colour
    noise_sigma: float  # sensor noise std (grey levels)
    light_angle: float  # direction shadows fall (rad)
    jitter_px: tuple[float, float]  # camera shift against the nominal mapping

    @staticmethod
    def sample(rng: np.random.Generator) -> Look:
        return Look(
            gain=float(rng.uniform(0.8, 1.2)),
            contrast=float(rng.uniform(0.8, 1.2)),
            shade=tuple(float(v) for v in rng.uniform(-10, 10, 3)),
            noise_sigma=float(rng.uniform(2.0, 6.0)),
            light_angle=float(rng.uniform(0, 2 * math.pi)),
            jitter_px=tuple(float(v) for v in rng.uniform(-3, 3, 2)),
        )

    @staticmethod
    def neutral() -> Look:
        return Look(1.0, 1.0, (0.0, 0.0, 0.0), 0.0, math.radians(225), (0.0, 0.0))


# Base colours (RGB). One red hue; shading tells surfaces apart.
BOARD = (168, 38, 36)
BOARD_EDGE = (120, 24, 24)
PEG_TOP = (196, 52, 46)
PEG_RIM = (140, 30, 28)
BLOCK_TOP = (206, 60, 52)
BLOCK_RAISED = (224, 72, 62)
BLOCK_EDGE = (112, 22, 22)
HOLE = (92, 16, 16)
SHAFT = (150, 152, 158)
SHAFT_EDGE = (70, 72, 78)
JAW = (196, 198, 204)
JAW_EDGE = (60, 62, 66)
SHADOW_GAIN = 0.55
SHAFT_DIR = np.array([0.45, 1.0]) / math.hypot(0.45, 1.0)  # towards the arm's base
SHAFT_WIDTH_MM = 6.0
JAW_W_MM, JAW_L_MM = 1.3, 4.2
# The registration fiducial: a blue ball on a clip on the shaft, drawn only when a renderer is
# given one (``Renderer.fiducial``); frames without it are unchanged.
FIDUCIAL = (40, 90, 225)
FIDUCIAL_EDGE = (20, 45, 140)
FIDUCIAL_ALONG_MM = 14.0  # ball centre from the jaw tip, along the shaft (top view)
FIDUCIAL_RADIUS_MM = 3.0  # ball radius (a 6 mm ball)


@dataclass(frozen=True)
class Fiducial:
    """A ball on the shaft, ``along_mm`` from the tip towards the arm's base (top view)."""

    along_mm: float = FIDUCIAL_ALONG_MM
    radius_mm: float = FIDUCIAL_RADIUS_MM

    def offset_mm(self) -> np.ndarray:
        """The ball centre minus the tip, board mm (the shaft's direction is fixed)."""
        return SHAFT_DIR * self.along_mm


def mapping_scale(affine: np.ndarray) -> float:
    """Pixels per millimetre of a 2x3 similarity mapping (with or without a reflection)."""
    return float(math.sqrt(abs(np.linalg.det(np.asarray(affine)[:, :2]))))


def tool_polygons(
    x: float, y: float, roll: float, jaw: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray], np.ndarray]:
    """The instrument's outline in board mm: tip, wrist centre, shaft, the two fingers and the
    shaft's lit inner strip. One home for the tool's shape, shared by the RGB and depth images."""
    tip = np.array([x, y])
    n = np.array([math.cos(roll), math.sin(roll)])  # jaws open along n
    t = np.array([-n[1], n[0]])
    wrist = tip + SHAFT_DIR * 3.5
    far = tip + SHAFT_DIR * 200.0
    side = np.array([-SHAFT_DIR[1], SHAFT_DIR[0]]) * SHAFT_WIDTH_MM / 2
    shaft = np.array([wrist + side, far + side, far - side, wrist - side])
    spread = 0.7 + 2.3 * jaw
    fingers = []
    for sgn in (-1.0, 1.0):
        c = tip + sgn * spread * n
        fingers.append(
            np.array(
                [
                    c + JAW_W_MM / 2 * n + JAW_L_MM / 2 * t,
                    c - JAW_W_MM / 2 * n + JAW_L_MM / 2 * t,
                    c - JAW_W_MM / 2 * n - JAW_L_MM / 2 * t,
                    c + JAW_W_MM / 2 * n - JAW_L_MM / 2 * t,
                ]
            )
        )
    inner = np.array([wrist + side * 0.7, far + side * 0.7, far - side * 0.7, wrist - side * 0.7])
    return tip, wrist, shaft, fingers, inner


class Renderer:
    """Draws frames for one episode's ``Look``. Static parts are drawn once."""

    def __init__(self, cam: CameraModel, look: Look, affine: np.ndarray | None = None) -> None:
        """``affine``: the mount's true board->pixel mapping (``CameraProfile.true_affine``);
        None = the nominal ``cam.affine``. The look's jitter moves the picture against it."""
        self.cam = cam
        self.look = look
        self.fiducial: Fiducial | None = None  # set to draw a registration ball on the shaft
        a = cam.affine.copy() if affine is None else np.array(affine, dtype=float)
        a[:, 2] += np.asarray(look.jitter_px)
        self.affine = a
        self.px_per_mm = cam.px_per_mm if affine is None else mapping_scale(a)
        self.light = np.array([math.cos(look.light_angle), math.sin(look.light_angle)])
        self._colors: dict[tuple[int, int, int], tuple[int, int, int]] = {}
        self.background = self._draw_background()
        self._static_key: tuple | None = None
        self._static = self.background
        self._noise_bank = self._make_noise(
            np.random.default_rng(int(abs(look.light_angle) * 1e6) % (2**32))
        )

    # --- helpers ------------------------------------------------------------------------------
    def c(self, rgb: tuple[int, int, int], shadow: bool = False) -> tuple[int, int, int]:
        """Apply the look (gain, contrast, shade) to a base colour."""
        key = (rgb, shadow)
        if key not in self._colors:
            lk = self.look
            v = np.array(rgb, dtype=float) * (SHADOW_GAIN if shadow else 1.0)
            v = (v - 128.0) * lk.contrast + 128.0
            v = v * lk.gain + np.array(lk.shade)
            self._colors[key] = tuple(int(x) for x in np.clip(v, 0, 255))
        return self._colors[key]

    def px(self, xy: np.ndarray) -> np.ndarray:
        """World mm -> fixed-point pixel coordinates for cv2 drawing (jittered mapping)."""
        xy = np.asarray(xy, dtype=float)
        uv = xy @ self.affine[:, :2].T + self.affine[:, 2]
        return np.round(uv * _SCALE).astype(np.int32)

    def r(self, mm: float) -> int:
        return int(round(mm * self.px_per_mm * _SCALE))

    def _poly(self, img: np.ndarray, pts_mm: np.ndarray, color: tuple[int, int, int]) -> None:
        cv2.fillPoly(img, [self.px(pts_mm)], color, cv2.LINE_AA, SUBPIX)

    def _circle(
        self,
        img: np.ndarray,
        xy: np.ndarray,
        radius_mm: float,
        color: tuple[int, int, int],
        thickness: int = -1,
    ) -> None:
        p = self.px(xy)
        cv2.circle(
            img, (int(p[0]), int(p[1])), self.r(radius_mm), color, thickness, cv2.LINE_AA, SUBPIX
        )

    def _make_noise(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        h, w = self.cam.height + 16, self.cam.width + 16
        n = rng.normal(0.0, self.look.noise_sigma, (h, w, 3))
        return (np.clip(n, 0, 255).astype(np.uint8), np.clip(-n, 0, 255).astype(np.uint8))

    # --- scene --------------------------------------------------------------------------------
    def _draw_background(self) -> np.ndarray:
        img = np.empty((self.cam.height, self.cam.width, 3), np.uint8)
        img[:] = self.c(BOARD_EDGE, shadow=True)
        board = np.array(
            [[0, 0], [g.BOARD_W_MM, 0], [g.BOARD_W_MM, g.BOARD_H_MM], [0, g.BOARD_H_MM]]
        )
        self._poly(img, board, self.c(BOARD))
        for peg in g.PEGS_MM:  # tall pegs cast long shadows
            for k in np.linspace(0.0, 6.0, 7):
                self._circle(img, peg + self.light * k, g.PEG_RADIUS_MM, self.c(BOARD, True))
        for peg in g.PEGS_MM:
            self._circle(img, peg, g.PEG_RADIUS_MM, self.c(PEG_RIM))
            self._circle(img, peg, g.PEG_RADIUS_MM * 0.8, self.c(PEG_TOP))
        return img

    def _draw_block(self, img: np.ndarray, x: float, y: float, yaw: float, state: str) -> None:
        centre = np.array([x, y])
        tri = g.block_vertices(x, y, yaw)
        raised = state in ("in_jaws", "on_peg_top")
        lift = 9.0 if state == "in_jaws" else (5.0 if state == "on_peg_top" else 2.5)
        self._poly(img, tri + self.light * lift, self.c(BOARD, True))
        self._poly(img, tri, self.c(BLOCK_EDGE))
        inner = centre + (tri - centre) * 0.9
        self._poly(img, inner, self.c(BLOCK_RAISED if raised else BLOCK_TOP))
        self._circle(img, centre, g.BLOCK_HOLE_RADIUS_MM, self.c(HOLE))
        # Whatever peg lies under the hole shows through it (pegs are taller than blocks).
        for peg in g.PEGS_MM:
            if np.hypot(*(peg - centre)) < g.BLOCK_HOLE_RADIUS_MM + g.PEG_RADIUS_MM:
                self._circle(img, peg, g.PEG_RADIUS_MM, self.c(PEG_RIM))
                self._circle(img, peg, g.PEG_RADIUS_MM * 0.8, self.c(PEG_TOP))
        self._circle(
            img,
            centre,
            g.BLOCK_HOLE_RADIUS_MM,
            self.c(BLOCK_EDGE),
            thickness=self.r(0.25) // _SCALE or 1,
        )

    def _draw_tool(
        self, img: np.ndarray, x: float, y: float, roll: float, height: float, jaw: float
    ) -> None:
        lift = 3.0 + 10.0 * (1.0 - height)  # shadow offset grows with height above the board
        tip, wrist, shaft, fingers, inner = tool_polygons(x, y, roll, jaw)
        for poly in [shaft, *fingers]:  # shadows first
            self._poly(img, poly + self.light * lift, self.c(BOARD, True))
        for f in fingers:
            self._poly(img, f * 1.0, self.c(JAW_EDGE))
            self._poly(img, tip + (f - tip) * 0.92, self.c(JAW))
        self._circle(img, wrist, SHAFT_WIDTH_MM / 2, self.c(SHAFT_EDGE))
        self._poly(img, shaft, self.c(SHAFT_EDGE))
        self._poly(img, inner, self.c(SHAFT))
        self._circle(img, wrist, SHAFT_WIDTH_MM / 2 * 0.7, self.c(SHAFT))
        if self.fiducial is not None:
            c = tip + self.fiducial.offset_mm()
            self._circle(img, c, self.fiducial.radius_mm, self.c(FIDUCIAL_EDGE))
            self._circle(img, c, self.fiducial.radius_mm * 0.85, self.c(FIDUCIAL))

    def render(
        self,
        blocks: list[tuple[float, float, float, str]],
        tip: tuple[float, float, float],
        height: float,
        jaw: float,
        noise_seed: int = 0,
    ) -> np.ndarray:
        """One RGB frame (H, W, 3) uint8."""
        held = [b for b in blocks if b[3] == "in_jaws"]
        resting = tuple(b for b in blocks if b[3] != "in_jaws" and -20 < b[0] < 130)
        if resting != self._static_key:  # blocks at rest are drawn once into a cached layer
            layer = self.background.copy()
            for b in resting:
                self._draw_block(layer, *b)
            self._static_key, self._static = resting, layer
        img = self._static.copy()
        for b in held:
            self._draw_block(img, *b)
        self._draw_tool(img, *tip, height, jaw)
        if self.look.noise_sigma > 0:
            pos, neg = self._noise_bank
            oy, ox = (noise_seed * 7) % 16, (noise_seed * 13) % 16
            h, w = self.cam.height, self.cam.width
            cv2.add(img, pos[oy : oy + h, ox : ox + w], dst=img)
            cv2.subtract(img, neg[15 - oy : 15 - oy + h, 15 - ox : 15 - ox + w], dst=img)
        return img
