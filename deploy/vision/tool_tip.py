"""Where the instrument's tip is in a full camera frame, from colour alone.

The scene is uniformly red and the instrument grey metal (the premise the paper's colour crop
rests on), so the tool is the large low-saturation region of the frame, and it enters from the
frame's edge: the arm holds it from outside the view. ``locate_tool_tip`` finds that region,
fits its long axis, and walks along it from the end inside the frame to where the mask first
reaches the shaft's width; the tip lies ``tip_offset_mm`` back from there, on the shaft's
centre line.

This is a coarse detector: it answers "where is the tool, to about a millimetre" so that the
servo can bring a tool that stopped far from its goal back into the crop the ensemble looks at
(``deploy.policy.servo``, the re-approach). The fine position stays the ensemble's job.
Numpy + OpenCV only, like ``deploy.policy.preprocess``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["ToolTip", "ToolTipConfig", "grey_mask", "locate_tool_tip"]


@dataclass(frozen=True)
class ToolTipConfig:
    """Thresholds of the detector, in HSV on OpenCV's 8-bit scale and in board millimetres.

    The defaults fit sim2d's large needle driver (a 6 mm shaft ending in a rounded wrist, two
    4.2 mm fingers); a real instrument needs its own ``shaft_width_mm`` and ``tip_offset_mm``
    (docs/DEPLOY.md, "Re-approach").
    """

    # Measured on sim2d frames over random looks: 99.9 % of the tool's pixels have saturation
    # <= 99 and value >= 55; 99.99 % of the red scene's have saturation >= 86.
    sat_max: int = 90  # a pixel is grey at or below this saturation
    val_min: int = 45  # ... and at or above this value (the darkest shadows are not metal)
    min_area_mm2: float = 25.0  # a grey region smaller than this is not the tool
    max_area_mm2: float = 2500.0  # nor one larger (a grey frame, a washed-out picture)
    min_elongation: float = 1.5  # nor one less than this times longer than it is wide (std)
    shaft_width_mm: float = 6.0  # the shaft's diameter as seen from above
    full_fraction: float = 0.8  # a section is full width at this share of the shaft's own width
    # From the first full-width section to the tip point: 1.3 mm leaves no mean error along the
    # shaft on sim2d frames (the wrist's rounded end and the fingers, over all jaw rolls).
    tip_offset_mm: float = 1.3
    border_px: int = 2  # the region must reach this close to the frame's edge

    def __post_init__(self) -> None:
        for name in ("sat_max", "val_min"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 255:
                raise ValueError(f"ToolTipConfig.{name} must be an integer 0..255, got {v!r}")
        for name in (
            "min_area_mm2",
            "max_area_mm2",
            "min_elongation",
            "shaft_width_mm",
            "full_fraction",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"ToolTipConfig.{name} must be a positive number, got {v!r}")
        if self.full_fraction > 1:
            raise ValueError(f"ToolTipConfig.full_fraction must be <= 1, got {self.full_fraction}")
        if not (isinstance(self.tip_offset_mm, (int, float)) and math.isfinite(self.tip_offset_mm)):
            raise ValueError(
                f"ToolTipConfig.tip_offset_mm must be finite, got {self.tip_offset_mm}"
            )
        if isinstance(self.border_px, bool) or not isinstance(self.border_px, int):
            raise ValueError(f"ToolTipConfig.border_px must be an integer, got {self.border_px!r}")


@dataclass(frozen=True)
class ToolTip:
    """A detection: the tip's pixel (u, v), the unit axis pointing from the tip towards the arm's
    base (image coordinates) and the region's area in pixels."""

    uv: np.ndarray
    axis: np.ndarray
    area_px: int


def grey_mask(rgb: np.ndarray, cfg: ToolTipConfig = ToolTipConfig()) -> np.ndarray:
    """bool (H, W): the pixels that look like the grey instrument."""
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    return (hsv[..., 1] <= cfg.sat_max) & (hsv[..., 2] >= cfg.val_min)


def locate_tool_tip(
    rgb: np.ndarray, px_per_mm: float, cfg: ToolTipConfig = ToolTipConfig()
) -> ToolTip | None:
    """The instrument's tip in ``rgb`` (uint8 (H, W, 3)), or None when no tool is in view.

    ``px_per_mm`` is the camera's scale at the board. None means: no grey region of the tool's
    size and shape, or the largest one does not reach the frame's edge (then it is not an
    instrument held from outside), or it has no full-width section (only the fingers in view).
    """
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"locate_tool_tip takes uint8 (H, W, 3) RGB, got {a.dtype} {a.shape}")
    if not (math.isfinite(px_per_mm) and px_per_mm > 0):
        raise ValueError(f"px_per_mm must be positive, got {px_per_mm!r}")
    mask = grey_mask(a, cfg).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n < 2:
        return None
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    area = int(stats[best, cv2.CC_STAT_AREA])
    if not cfg.min_area_mm2 * px_per_mm**2 <= area <= cfg.max_area_mm2 * px_per_mm**2:
        return None
    vs, us = np.nonzero(labels == best)
    pts = np.stack([us, vs], axis=1).astype(np.float64)
    h, w = mask.shape
    b = cfg.border_px
    at_edge = (us <= b) | (vs <= b) | (us >= w - 1 - b) | (vs >= h - 1 - b)
    if not at_edge.any():
        return None
    mean = pts.mean(axis=0)
    d = pts - mean
    vals, vecs = np.linalg.eigh(d.T @ d)
    if vals[-1] < cfg.min_elongation**2 * max(vals[0], 1e-9):
        return None  # not a shaft
    axis = vecs[:, -1]  # the long axis
    if float((d[at_edge] @ axis).mean()) < 0:  # point it towards where the tool leaves the frame
        axis = -axis
    s = d @ axis
    lat = d @ np.array([-axis[1], axis[0]])
    # Grey pixels per one-pixel section along the axis, from the inner end outwards; the
    # shaft's own width is the median section well behind the wrist (lighting can leave an
    # edge of it out of the mask), the widest section when too little shaft is in view.
    s0 = float(s.min())
    counts = np.bincount(np.floor(s - s0).astype(int)).astype(np.float64)
    sw = cfg.shaft_width_mm * px_per_mm
    smooth = np.convolve(counts, np.ones(3) / 3.0, mode="same")
    shaft = smooth[int(2 * sw) : -2]
    width = float(np.median(shaft)) if shaft.size >= sw else float(np.max(smooth))
    hit = np.nonzero(smooth >= cfg.full_fraction * width)[0]
    if hit.size == 0:
        return None
    s_full = s0 + float(hit[0])
    # The centre line from the shaft behind the wrist (a shaft width on, two widths long).
    behind = (s > s_full + sw) & (s < s_full + 3 * sw)
    c_lat = float(np.median(lat[behind])) if behind.sum() > sw else float(np.median(lat))
    s_tip = s_full - cfg.tip_offset_mm * px_per_mm
    normal = np.array([-axis[1], axis[0]])
    uv = mean + s_tip * axis + c_lat * normal
    return ToolTip(uv=uv, axis=axis.copy(), area_px=area)
