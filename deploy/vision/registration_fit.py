"""The fits behind camera<->robot registration, numpy only.

- ``fit_affine_2d``: a 2x3 affine ``dst = A @ [src, 1]`` by least squares, for the orthographic
  top-down camera (robot mm -> pixels). Six parameters: it also takes up a small scale or shear
  between the two frames (a cable that stretches, a camera not quite square to the board).
- ``fit_rigid_3d``: rotation R and translation t (optionally a scale s) with
  ``dst ~ s R src + t``, for a pinhole RGB-D camera whose points are metric (Umeyama's closed
  form through an SVD of the cross-covariance; the sign of det(U V^T) is checked so that a
  mirrored point set never yields a reflection instead of a rotation).
- ``backproject``: pixel + depth + pinhole intrinsics -> a 3-D point in the camera frame.

Every fit refuses a degenerate point set (too few points, all on a line or a point) with a
``DegenerateFit`` that says why, and reports its residual RMS in the units of ``dst``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class DegenerateFit(ValueError):
    """A point set that does not determine the transform."""


@dataclass(frozen=True)
class AffineFit:
    matrix: np.ndarray  # (2, 3): dst = matrix[:, :2] @ src + matrix[:, 2]
    rms: float  # RMS residual, units of dst
    residuals: np.ndarray  # (N,) per-point residual norms
    n: int

    def apply(self, xy: np.ndarray) -> np.ndarray:
        return apply_affine(self.matrix, xy)


@dataclass(frozen=True)
class RigidFit:
    rotation: np.ndarray  # (3, 3), det = +1
    translation: np.ndarray  # (3,)
    scale: float  # 1.0 unless fitted
    rms: float  # RMS residual, units of dst
    residuals: np.ndarray  # (N,)
    n: int

    def apply(self, p: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(p, dtype=float) @ self.rotation.T + self.translation


def apply_affine(a: np.ndarray, xy: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return np.asarray(xy, dtype=float) @ a[:, :2].T + a[:, 2]


def invert_affine(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    lin = np.linalg.inv(a[:, :2])
    return np.column_stack([lin, -lin @ a[:, 2]])


def compose_affine(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """``outer(inner(x))`` as one 2x3 affine."""
    o, i = np.asarray(outer, dtype=float), np.asarray(inner, dtype=float)
    return np.column_stack([o[:, :2] @ i[:, :2], o[:, :2] @ i[:, 2] + o[:, 2]])


def _pairs(src: np.ndarray, dst: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray]:
    s, d = np.asarray(src, dtype=float), np.asarray(dst, dtype=float)
    if s.ndim != 2 or s.shape[1] != dim or d.shape[0] != s.shape[0] or d.ndim != 2:
        raise DegenerateFit(f"expected (N, {dim}) source and (N, k) target points")
    if not (np.isfinite(s).all() and np.isfinite(d).all()):
        raise DegenerateFit("points contain NaN or inf")
    return s, d


def spread_ratio(points: np.ndarray) -> float:
    """Smallest over largest singular value of the centred points: 0 for a line."""
    c = points - points.mean(axis=0)
    sv = np.linalg.svd(c, compute_uv=False)
    return float(sv[-1] / sv[0]) if sv[0] > 0 else 0.0


def fit_affine_2d(
    src: np.ndarray, dst: np.ndarray, min_points: int = 4, min_spread: float = 0.05
) -> AffineFit:
    """Least-squares 2x3 affine from (N, 2) ``src`` to (N, 2) ``dst``."""
    s, d = _pairs(src, dst, 2)
    if len(s) < max(3, min_points):
        raise DegenerateFit(f"{len(s)} points; an affine fit needs at least {max(3, min_points)}")
    ratio = spread_ratio(s)
    if ratio < min_spread:
        raise DegenerateFit(
            f"points are (nearly) collinear: spread ratio {ratio:.3f} < {min_spread}"
        )
    x = np.column_stack([s, np.ones(len(s))])
    sol, *_ = np.linalg.lstsq(x, d, rcond=None)
    a = sol.T
    res = np.linalg.norm(apply_affine(a, s) - d, axis=1)
    return AffineFit(a, float(np.sqrt(np.mean(res**2))), res, len(s))


def fit_rigid_3d(
    src: np.ndarray,
    dst: np.ndarray,
    with_scale: bool = False,
    min_points: int = 3,
    min_spread: float = 0.02,
) -> RigidFit:
    """Rotation, translation (and scale) with ``dst ~ s R src + t`` for (N, 3) points.

    The points may lie in one plane (a grid at one height), not on one line."""
    s, d = _pairs(src, dst, 3)
    if d.shape[1] != 3:
        raise DegenerateFit("target points must be (N, 3)")
    if len(s) < max(3, min_points):
        raise DegenerateFit(f"{len(s)} points; a rigid fit needs at least {max(3, min_points)}")
    cs = s - s.mean(axis=0)
    sv = np.linalg.svd(cs, compute_uv=False)
    if sv[0] <= 0 or sv[1] / sv[0] < min_spread:
        raise DegenerateFit("points are (nearly) collinear: the rotation about their line is free")
    mu_s, mu_d = s.mean(axis=0), d.mean(axis=0)
    cd = d - mu_d
    cov = cd.T @ cs / len(s)
    u, sig, vt = np.linalg.svd(cov)
    fix = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:  # the best orthogonal map is a reflection
        fix[2, 2] = -1.0
    r = u @ fix @ vt
    scale = (
        float(np.trace(np.diag(sig) @ fix) / np.mean(np.sum(cs**2, axis=1))) if with_scale else 1.0
    )
    t = mu_d - scale * r @ mu_s
    res = np.linalg.norm(scale * s @ r.T + t - d, axis=1)
    return RigidFit(r, t, scale, float(np.sqrt(np.mean(res**2))), res, len(s))


def backproject(
    uv: np.ndarray, depth_mm: np.ndarray | float, intrinsics: tuple[float, float, float, float]
) -> np.ndarray:
    """Camera-frame points (mm; x right, y down, z along the optical axis) for pixels ``uv``
    (N, 2) with depth along the optical axis ``depth_mm``; intrinsics = (fx, fy, cx, cy) px."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    uv = np.atleast_2d(np.asarray(uv, dtype=float))
    z = np.broadcast_to(np.asarray(depth_mm, dtype=float), (len(uv),))
    return np.column_stack([(uv[:, 0] - cx) / fx * z, (uv[:, 1] - cy) / fy * z, z])


def project(p: np.ndarray, intrinsics: tuple[float, float, float, float]) -> np.ndarray:
    """Pixels of camera-frame points (N, 3) mm: the inverse of ``backproject``."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    p = np.atleast_2d(np.asarray(p, dtype=float))
    return np.column_stack([fx * p[:, 0] / p[:, 2] + cx, fy * p[:, 1] / p[:, 2] + cy])
