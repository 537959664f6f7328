"""The board's frame on the PSM from three touched corners: ``origin_m`` and ``axes`` of a
``DvrkConfig`` (what ``PsmMapping`` maps the board's millimetres through).

The operator touches, with the closed jaws' tip, the board's origin corner, the corner along its
x edge (``BOARD_W_MM`` away) and the corner along its y edge (``BOARD_H_MM`` away), and reads
the three PSM positions (``measured_cp``, metres). The axes are the directions from the first
touch to the other two, made exactly orthonormal (the nearest rotation, or reflection when the
board is seen mirrored, by SVD), since ``PsmMapping`` inverts them by transposing; the origin is
the one that puts the board's three corners nearest the three touches (their mean residual).
What the touches say beyond that is reported, not hidden: how far each edge's length is from
the board's, how far from square the two edges are, how much the three heights differ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from deploy.core.kit import BOARD_H_MM, BOARD_W_MM

#: Touches this far off the board's size or squareness are refused: a wrong corner, a slip.
MAX_LENGTH_ERROR_MM = 5.0
MAX_SQUARENESS_ERROR_DEG = 5.0


@dataclass(frozen=True)
class BoardFrame:
    """``origin_m`` and ``axes`` for the ``DvrkConfig``, and what the touches say of them."""

    origin_m: tuple[float, float]
    axes: tuple[tuple[float, float], tuple[float, float]]
    board_z_m: float  # mean height of the three touches (the board's surface on the PSM)
    length_error_mm: tuple[float, float]  # touched edge length less the board's, x and y
    squareness_error_deg: float  # the touched edges' angle less 90 degrees
    height_spread_mm: float  # max - min of the three touches' heights (the board's tilt)


def board_frame(
    origin: np.ndarray, along_x: np.ndarray, along_y: np.ndarray,
    width_mm: float = BOARD_W_MM, height_mm: float = BOARD_H_MM,
) -> BoardFrame:  # fmt: skip
    """The frame from the three touched PSM positions (x, y, z metres each); ``ValueError``
    naming the problem for touches that are not finite, coincide, or are off the board's size
    or squareness by more than the limits above."""
    pts = [np.asarray(p, dtype=float).reshape(-1) for p in (origin, along_x, along_y)]
    for name, p in zip(("origin", "along x", "along y"), pts, strict=True):
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"the {name} touch must be three finite numbers (x, y, z m), got {p}")
        if np.any(np.abs(p) > 1.0):
            raise ValueError(f"the {name} touch {p.tolist()} is more than 1 m from the PSM base")
    o, px, py = pts
    ex, ey = 1e3 * (px[:2] - o[:2]), 1e3 * (py[:2] - o[:2])  # mm on the PSM's x-y plane
    lx, ly = float(np.linalg.norm(ex)), float(np.linalg.norm(ey))
    if min(lx, ly) < 1.0:
        raise ValueError(f"two touches coincide (edges {lx:.2f} mm and {ly:.2f} mm long)")
    length_error = (lx - width_mm, ly - height_mm)
    angle = math.degrees(math.acos(float(np.clip(ex @ ey / (lx * ly), -1.0, 1.0))))
    squareness = angle - 90.0
    if max(abs(v) for v in length_error) > MAX_LENGTH_ERROR_MM:
        raise ValueError(
            f"the touched edges are {lx:.1f} x {ly:.1f} mm, the board {width_mm:g} x "
            f"{height_mm:g} mm: touch the origin, then the corner along x, then along y"
        )
    if abs(squareness) > MAX_SQUARENESS_ERROR_DEG:
        raise ValueError(f"the touched edges meet at {angle:.1f} degrees, not 90: a wrong corner?")
    m = np.stack([ex / lx, ey / ly], axis=1)  # columns: the board's x and y on the PSM
    u, _, vt = np.linalg.svd(m)
    axes = u @ vt  # the nearest orthonormal matrix (keeps a reflection a reflection)
    heights = np.array([p[2] for p in pts])
    # the origin that fits all three touches best, with the board's own corner positions
    corners_mm = np.array([[0.0, 0.0], [width_mm, 0.0], [0.0, height_mm]])
    fitted = np.mean([p[:2] - 1e-3 * (axes @ c) for p, c in zip(pts, corners_mm, strict=True)], 0)
    return BoardFrame(
        origin_m=(float(fitted[0]), float(fitted[1])),
        axes=((float(axes[0, 0]), float(axes[0, 1])), (float(axes[1, 0]), float(axes[1, 1]))),
        board_z_m=float(heights.mean()),
        length_error_mm=(float(length_error[0]), float(length_error[1])),
        squareness_error_deg=float(squareness),
        height_spread_mm=float(1e3 * (heights.max() - heights.min())),
    )
