"""The paper's image preprocessing: a square crop around the target peg, then the colour crop.

This is the one implementation used on both sides of the train/deploy line (numpy + OpenCV
only, no torch): ``train.dataset`` calls it on recorded frames and ``deploy`` on live frames,
with the :class:`PreprocessConfig` that travels inside the exported ONNX file.

Steps (paper, Sec. "Image Filtering"):

1. Crop ``crop_size`` x ``crop_size`` pixels centred on the target peg's pixel position
   ``center_px = (u, v)`` (column, row). Parts of the crop outside the frame are padded with
   the background colour.
2. Colour crop: every *red* pixel farther than ``radius_px`` from the peg centre becomes the
   background colour. The scene (board, pegs, blocks) is uniformly red and told apart only by
   shading, so this removes neighbouring blocks while the grey instrument survives.

Pixel conventions: pixel centres sit at integer coordinates (OpenCV's convention); the crop's
top-left pixel is ``(round(u) - S // 2, round(v) - S // 2)`` with round-half-up, and the
colour-crop distance is measured from the exact (sub-pixel) ``center_px``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import cv2
import numpy as np

__all__ = ["PreprocessConfig", "crop_origin", "preprocess", "red_mask"]

PX_PER_MM = 7.5
"""Nominal camera scale of the simulated scene (the brief: about 7.5 px/mm)."""


@dataclass(frozen=True)
class PreprocessConfig:
    """Parameters of :func:`preprocess`. Serialisable with :meth:`to_dict` / :meth:`from_dict`.

    Hue is on OpenCV's 8-bit scale (0..179, red wraps around 0); saturation and value 0..255.
    A pixel is *red* when its hue is ``<= red_hue_low`` or ``>= red_hue_high`` and its
    saturation and value reach ``red_sat_min`` and ``red_val_min``.
    """

    crop_size: int = 150  # S: side of the square crop (px); the paper's 150
    radius_px: float = 10.5 * PX_PER_MM  # colour-crop radius around the peg (px), block-sized
    red_hue_low: int = 15  # hues 0..red_hue_low count as red
    red_hue_high: int = 165  # hues red_hue_high..179 count as red
    red_sat_min: int = 90  # minimum saturation of a red pixel (the grey tool is far below)
    red_val_min: int = 20  # minimum value of a red pixel (darker pixels are left alone)
    background: tuple[int, int, int] = (0, 0, 0)  # RGB written for padding and cropped pixels

    def __post_init__(self) -> None:
        # Normalise the background to a tuple of ints (it may come from JSON as a list).
        object.__setattr__(self, "background", tuple(int(c) for c in self.background))
        _check_int("crop_size", self.crop_size, 1, 4096)
        _check_num("radius_px", self.radius_px, 0.0, 1e5)
        _check_int("red_hue_low", self.red_hue_low, 0, 179)
        _check_int("red_hue_high", self.red_hue_high, 0, 180)
        _check_int("red_sat_min", self.red_sat_min, 0, 255)
        _check_int("red_val_min", self.red_val_min, 0, 255)
        if len(self.background) != 3:
            raise ValueError(f"background: expected 3 channels (RGB), got {self.background!r}")
        for c in self.background:
            _check_int("background", c, 0, 255)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (the background becomes a list)."""
        d = asdict(self)
        d["background"] = list(self.background)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PreprocessConfig:
        """Build from a dict as written by :meth:`to_dict`; unknown or missing keys are errors."""
        if not isinstance(d, dict):
            raise ValueError(f"PreprocessConfig: expected a dict, got {type(d).__name__}")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        missing = sorted(names - set(d))
        if unknown:
            raise ValueError(f"PreprocessConfig: unknown field(s) {unknown}")
        if missing:
            raise ValueError(f"PreprocessConfig: missing field(s) {missing}")
        bg = d["background"]
        if not isinstance(bg, (list, tuple)):
            raise ValueError(f"background: expected a list of 3 ints, got {bg!r}")
        return cls(**{**d, "background": tuple(bg)})


def _check_int(name: str, v: Any, lo: int, hi: int) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise ValueError(f"{name}: expected an integer, got {v!r}")
    if not lo <= v <= hi:
        raise ValueError(f"{name}: {v} outside the allowed range [{lo}, {hi}]")


def _check_num(name: str, v: Any, lo: float, hi: float) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: expected a number, got {v!r}")
    if not (math.isfinite(float(v)) and lo <= v <= hi):
        raise ValueError(f"{name}: {v} outside the allowed range [{lo}, {hi}]")


def crop_origin(center_px: np.ndarray | tuple[float, float], crop_size: int) -> tuple[int, int]:
    """Top-left pixel ``(u0, v0)`` of the crop centred on ``center_px`` (round half up)."""
    u, v = float(center_px[0]), float(center_px[1])
    if not (math.isfinite(u) and math.isfinite(v)):
        raise ValueError(f"center_px must be finite, got {center_px!r}")
    half = crop_size // 2
    return math.floor(u + 0.5) - half, math.floor(v + 0.5) - half


def red_mask(rgb: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    """Boolean (H, W) mask of the pixels of an RGB uint8 image that count as red."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    hue_ok = (h <= cfg.red_hue_low) | (h >= cfg.red_hue_high)
    return hue_ok & (s >= cfg.red_sat_min) & (v >= cfg.red_val_min)


def preprocess(rgb: np.ndarray, center_px: Any, cfg: PreprocessConfig) -> np.ndarray:
    """Crop and colour-crop one RGB frame around the target peg.

    Args:
        rgb: uint8 (H, W, 3) RGB frame.
        center_px: the target peg centre in pixels, (u, v) = (column, row); may be fractional.
        cfg: preprocessing parameters.

    Returns:
        A new uint8 (S, S, 3) array, S = ``cfg.crop_size``.
    """
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    s = cfg.crop_size
    u0, v0 = crop_origin(center_px, s)
    height, width = rgb.shape[:2]
    bg = np.asarray(cfg.background, dtype=np.uint8)
    out = np.empty((s, s, 3), dtype=np.uint8)
    out[...] = bg
    # Intersection of the crop window with the frame.
    cu0, cv0 = max(u0, 0), max(v0, 0)
    cu1, cv1 = min(u0 + s, width), min(v0 + s, height)
    if cu1 > cu0 and cv1 > cv0:
        out[cv0 - v0 : cv1 - v0, cu0 - u0 : cu1 - u0] = rgb[cv0:cv1, cu0:cu1]
    # Colour crop: red pixels beyond the radius (measured from the exact centre) -> background.
    du = float(center_px[0]) - u0
    dv = float(center_px[1]) - v0
    far = _far_mask(s, du, dv, float(cfg.radius_px))
    out[far & red_mask(out, cfg)] = bg
    return out


_GRID_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _far_mask(s: int, du: float, dv: float, radius: float) -> np.ndarray:
    """(S, S) mask of crop pixels farther than ``radius`` from (du, dv) in crop coordinates."""
    grid = _GRID_CACHE.get(s)
    if grid is None:
        idx = np.arange(s, dtype=np.float32)
        grid = (idx[None, :], idx[:, None])
        _GRID_CACHE[s] = grid
    cols, rows = grid
    d2 = (cols - np.float32(du)) ** 2 + (rows - np.float32(dv)) ** 2
    return d2 > np.float32(radius) ** 2
