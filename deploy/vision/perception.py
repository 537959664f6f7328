"""Where the pegs and blocks are, from one top-down RGB-D frame (numpy + OpenCV only).

Input: the colour image, a height image aligned with it (float32 mm above the board plane, NaN
where the sensor returned nothing) and a board(mm)->pixel mapping that is only a *prior*: the
nominal camera mapping, or a registered one. Output, in the board frame (= the robot base frame
once the board is registered to the robot, docs/PERCEPTION.md):

1. Pegs: connected blobs in the peg-top height band, of a peg's size and roundness. Each blob is
   matched to the kit's layout through the prior, then a similarity (rotation, one scale, shift;
   with the prior's handedness) is fitted robustly: two-point RANSAC, least squares on the
   inliers, a second matching through the fit, least squares again. Blocks and the tool hide
   some pegs; at least ``min_pegs`` must agree. The fit is this frame's camera->board
   registration, so the mount's error against the prior does not reach the block poses.
2. Blocks: for each peg, the block-top pixels in the ring that every block sitting on it covers
   whatever its yaw (4.7-5.5 mm from the peg: between the hole and the middle of a wall) tell
   whether a block is there; a ring mostly hidden makes the peg *occluded*. The yaw is searched
   coarsely (a triangle template over the 120 deg of symmetry), then centre and yaw are refined
   from the first and third complex moments of the block-top pixels inside the fitted triangle;
   pixels hidden by something higher (the tool, a held block) or without a return are filled in
   from the current fit, so a half-hidden block is not pulled towards its visible part; a last
   fine template search sets the yaw from seen pixels only. A block whose centre is within
   ``seat_radius_mm`` of the peg sits on it; one farther off is not reported on that peg.
3. Block ids: ``BlockTracker`` keeps them stable over a trial (see its docstring).

A frame where the board is not found, or where the layout fit leaves a residual above
``max_residual_mm``, is refused with a ``PerceptionError`` naming what failed; nothing is
guessed. The colour image is checked for shape only: the kit is uniformly red, so the height
image carries the information.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from deploy.core import kit

TWO_THIRDS_PI = 2.0 * math.pi / 3.0


class PerceptionError(RuntimeError):
    """A frame the localisation refuses; the message says what failed."""


class BoardNotFound(PerceptionError):
    """Too few pegs were found, or the board is far from where the prior says."""


class FitResidualTooHigh(PerceptionError):
    """The pegs found do not fit the kit's layout closely enough."""


@dataclass(frozen=True)
class PerceptionConfig:
    """Thresholds of the localisation. Millimetres unless named otherwise."""

    peg_band_mm: tuple[float, float] = (19.5, 27.5)  # peg tops (23.5 mm) +- sensor noise
    block_band_mm: tuple[float, float] = (10.5, 19.5)  # block tops (15 mm) on a peg or board
    peg_area_range: tuple[float, float] = (0.45, 1.5)  # blob area / a peg top's area
    min_pegs: int = 5  # pegs that must agree with the layout fit
    match_radius_mm: float = 7.0  # prior error tolerated when matching blobs to the layout
    inlier_mm: float = 0.6  # RANSAC inlier distance
    max_residual_mm: float = 0.5  # RMS residual of the layout fit above which a frame is refused
    max_prior_shift_mm: float = 8.0  # the board may sit this far from where the prior puts it
    # The ring every block sitting on the peg covers, whatever its yaw (between the hole,
    # 4.5 mm, and the middle of a wall, 5.6 mm): it alone says whether a block is there.
    annulus_mm: tuple[float, float] = (4.7, 5.5)
    block_fraction: float = 0.3  # block-top share of the ring's seen pixels: a block is there
    min_seen_fraction: float = 0.25  # below this share of the ring seen, the peg is occluded
    seat_radius_mm: float = 3.0  # block centre to peg: the block sits on the peg
    refine_iterations: int = 3  # moment refinements (more drift on half-hidden blocks)

    def __post_init__(self) -> None:
        for name in ("peg_band_mm", "block_band_mm", "peg_area_range", "annulus_mm"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"PerceptionConfig.{name} must be (low, high), got {(lo, hi)}")
        if self.min_pegs < 2:
            raise ValueError(f"PerceptionConfig.min_pegs must be >= 2, got {self.min_pegs}")
        for name in ("inlier_mm", "max_residual_mm", "match_radius_mm", "seat_radius_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PerceptionConfig.{name} must be > 0")


@dataclass(frozen=True)
class BoardFit:
    """The layout fit: this frame's board(mm)->pixel similarity and how well it fits."""

    board_to_px: np.ndarray  # (2, 3)
    residual_mm: float  # RMS distance of the inlier pegs from the fitted layout
    pegs_seen: tuple[int, ...]  # peg ids whose blob agreed with the fit
    pegs_px: np.ndarray  # (12, 2) measured blob centres, NaN where not seen

    def px_to_board(self, uv: np.ndarray) -> np.ndarray:
        inv = cv2.invertAffineTransform(self.board_to_px)
        return np.asarray(uv, dtype=float) @ inv[:, :2].T + inv[:, 2]


@dataclass(frozen=True)
class SeenBlock:
    """A block found on a peg (the fields of the coarse planner's block observation)."""

    block_id: int  # -1 until a ``BlockTracker`` assigns one
    peg_id: int | None
    x: float
    y: float
    yaw: float  # rad, in [0, 120 deg): the block is symmetric under a third of a turn
    stale: bool = False  # True: not seen in this frame (occluded), last seen pose kept


@dataclass(frozen=True)
class VisionObservation:
    """Pegs and blocks in the board frame, with the fit they rest on."""

    pegs: np.ndarray  # (12, 2) mm: measured where seen, the layout where hidden
    blocks: list[SeenBlock]
    fit: BoardFit
    occluded_pegs: tuple[int, ...] = ()  # pegs too hidden to tell whether a block is there


# --- the layout fit -------------------------------------------------------------------------------
def _handedness(affine: np.ndarray) -> float:
    return -1.0 if np.linalg.det(np.asarray(affine)[:, :2]) < 0 else 1.0


def fit_similarity(board_mm: np.ndarray, px: np.ndarray, hand: float) -> np.ndarray:
    """Least-squares similarity board(mm)->pixel with the given handedness (+1, or -1 for a
    mapping that mirrors, as an image's downward v does). Returns the 2x3 matrix."""
    z = board_mm[:, 0] + 1j * hand * board_mm[:, 1]
    w = px[:, 0] + 1j * px[:, 1]
    zc, wc = z - z.mean(), w - w.mean()
    a = np.sum(wc * np.conj(zc)) / max(float(np.sum(np.abs(zc) ** 2)), 1e-12)
    b = w.mean() - a * z.mean()
    p, q = float(a.real), float(a.imag)
    return np.array([[p, -q * hand, b.real], [q, p * hand, b.imag]])


def _apply(affine: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return np.asarray(xy, dtype=float) @ affine[:, :2].T + affine[:, 2]


def _scale(affine: np.ndarray) -> float:
    return float(math.sqrt(abs(np.linalg.det(affine[:, :2]))))


def find_peg_blobs(height: np.ndarray, px_per_mm: float, cfg: PerceptionConfig) -> np.ndarray:
    """Centres (N, 2) in pixels of blobs that look like peg tops."""
    lo, hi = cfg.peg_band_mm
    with np.errstate(invalid="ignore"):
        band = ((height >= lo) & (height <= hi)).astype(np.uint8)
    band = cv2.morphologyEx(band, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    n, _, stats, cents = cv2.connectedComponentsWithStats(band, connectivity=8)
    d = 2.0 * kit.PEG_RADIUS_MM * px_per_mm
    area0 = math.pi * (d / 2) ** 2
    out = []
    for i in range(1, n):
        w, h, area = stats[i, cv2.CC_STAT_WIDTH], stats[i, cv2.CC_STAT_HEIGHT], stats[i, 4]
        if not cfg.peg_area_range[0] <= area / area0 <= cfg.peg_area_range[1]:
            continue
        if not (0.6 * d <= w <= 1.4 * d and 0.6 * d <= h <= 1.4 * d):
            continue
        if not 0.6 <= area / float(w * h) <= 0.92:  # a disc fills pi/4 of its box
            continue
        out.append(cents[i])
    return np.array(out, dtype=float).reshape(-1, 2)


def _match(blobs_px: np.ndarray, affine: np.ndarray, radius_mm: float) -> list[tuple[int, int]]:
    """(blob index, peg id) pairs: each blob to its nearest layout peg within ``radius_mm``,
    each peg at most once (the nearest blob wins)."""
    if len(blobs_px) == 0:
        return []
    mm = _apply(cv2.invertAffineTransform(affine), blobs_px)
    d = np.linalg.norm(mm[:, None, :] - kit.PEGS_MM[None, :, :], axis=2)
    pairs = []
    used_b, used_p = set(), set()
    for flat in np.argsort(d, axis=None):
        b, p = divmod(int(flat), kit.N_PEGS)
        if d[b, p] > radius_mm:
            break
        if b in used_b or p in used_p:
            continue
        used_b.add(b)
        used_p.add(p)
        pairs.append((b, p))
    return pairs


def locate_board(
    height: np.ndarray, prior: np.ndarray, cfg: PerceptionConfig | None = None
) -> BoardFit:
    """Fit the kit's peg layout to the peg blobs of ``height``. Raises ``BoardNotFound`` or
    ``FitResidualTooHigh``."""
    cfg = cfg or PerceptionConfig()
    prior = np.asarray(prior, dtype=float)
    hand, s = _handedness(prior), _scale(prior)
    blobs = find_peg_blobs(height, s, cfg)
    pairs = _match(blobs, prior, cfg.match_radius_mm)
    if len(pairs) < cfg.min_pegs:
        raise BoardNotFound(
            f"board not found: {len(pairs)} peg(s) near the prior's layout "
            f"({len(blobs)} peg-like blob(s)); need {cfg.min_pegs}"
        )
    src = np.array([kit.PEGS_MM[p] for _, p in pairs])
    dst = np.array([blobs[b] for b, _ in pairs])
    # Two-point RANSAC, every pair a hypothesis, all at once in complex numbers: with
    # z = x + i*hand*y and w = u + i*v a similarity is w = a z + b.
    z = src[:, 0] + 1j * hand * src[:, 1]
    w = dst[:, 0] + 1j * dst[:, 1]
    ii, jj = np.triu_indices(len(pairs), 1)
    a2 = (w[jj] - w[ii]) / (z[jj] - z[ii])
    b2 = w[ii] - a2 * z[ii]
    err = np.abs(a2[:, None] * z[None, :] + b2[:, None] - w[None, :]) / np.abs(a2)[:, None]
    inl = err < cfg.inlier_mm
    key = inl.sum(axis=1) * 1e6 - np.where(inl, err, 0.0).sum(axis=1)  # most, then tightest
    best = inl[int(np.argmax(key))]
    a = fit_similarity(src[best], dst[best], hand)
    pairs = _match(blobs, a, 2.0 * cfg.inlier_mm + 0.5)  # everything that agrees with the fit
    src = np.array([kit.PEGS_MM[p] for _, p in pairs]).reshape(-1, 2)
    dst = np.array([blobs[b] for b, _ in pairs]).reshape(-1, 2)
    if len(pairs) < cfg.min_pegs:
        raise BoardNotFound(f"board not found: only {len(pairs)} peg(s) agree with the layout")
    a = fit_similarity(src, dst, hand)
    err = np.linalg.norm(_apply(a, src) - dst, axis=1) / _scale(a)
    residual = float(np.sqrt(np.mean(err**2)))
    centre = np.array([kit.BOARD_W_MM / 2, kit.BOARD_H_MM / 2])
    shift = float(np.linalg.norm(_apply(a, centre) - _apply(prior, centre))) / s
    if shift > cfg.max_prior_shift_mm or not 0.9 < _scale(a) / s < 1.1:
        raise BoardNotFound(
            f"board not found: the fitted board is {shift:.1f} mm and "
            f"{100 * (_scale(a) / s - 1):+.1f} % in scale from the prior"
        )
    if residual > cfg.max_residual_mm:
        raise FitResidualTooHigh(
            f"peg layout fit residual {residual:.2f} mm > {cfg.max_residual_mm} mm "
            f"over {len(pairs)} pegs"
        )
    pegs_px = np.full((kit.N_PEGS, 2), np.nan)
    for b, p in pairs:
        pegs_px[p] = blobs[b]
    return BoardFit(a, residual, tuple(sorted(p for _, p in pairs)), pegs_px)


# --- blocks ---------------------------------------------------------------------------------------
def _wall_normals(yaw: float | np.ndarray) -> np.ndarray:
    """Unit outward wall normals (..., 3, 2): opposite each corner (corner 0 along yaw + 90 deg)."""
    a = np.asarray(yaw)[..., None] - math.pi / 2 + np.arange(3) * TWO_THIRDS_PI
    return np.stack([np.cos(a), np.sin(a)], axis=-1)


def _outside(d: np.ndarray, yaw: float | np.ndarray) -> np.ndarray:
    """Distance (mm, >0 outside) of offsets ``d`` (N, 2) from the triangle's walls: max over
    walls of (d . n - inradius). With a yaw array (K,), returns (K, N)."""
    n = _wall_normals(yaw)  # (3, 2) or (K, 3, 2)
    p = d @ np.swapaxes(n, -1, -2)  # (..., N, 3)
    return np.maximum(np.maximum(p[..., 0], p[..., 1]), p[..., 2]) - kit.BLOCK_INRADIUS_MM


def _reference_moment() -> complex:
    """Third complex moment of the yaw-0 block top (triangle minus hole), sampled finely."""
    r = kit.BLOCK_CIRCUMRADIUS_MM
    g = np.arange(-r, r, 0.05) + 0.025
    xx, yy = np.meshgrid(g, g)
    d = np.stack([xx.ravel(), yy.ravel()], axis=1)
    keep = (_outside(d, 0.0) <= 0) & (np.hypot(d[:, 0], d[:, 1]) >= kit.BLOCK_HOLE_RADIUS_MM)
    z = d[keep, 0] + 1j * d[keep, 1]
    return complex(np.sum(z**3))


_M3_REF = _reference_moment()
_YAW_GRID = np.radians(np.arange(0.0, 120.0, 4.0))
_YAW_FINE = np.radians(np.arange(-2.0, 2.01, 0.25))
STRIDE = 2  # block fits use every second pixel in u and v


def _roi(fit: BoardFit, peg: int, radius_mm: float, shape: tuple[int, int]):
    """Pixel indices and board-frame offsets (from the peg) of pixels within ``radius_mm``."""
    c = _apply(fit.board_to_px, kit.PEGS_MM[peg])
    rp = radius_mm * _scale(fit.board_to_px)
    u0, u1 = max(int(c[0] - rp), 0), min(int(c[0] + rp) + 2, shape[1])
    v0, v1 = max(int(c[1] - rp), 0), min(int(c[1] + rp) + 2, shape[0])
    if u1 <= u0 or v1 <= v0:
        return None
    vv, uu = np.mgrid[v0:v1:STRIDE, u0:u1:STRIDE]
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(float)
    d = fit.px_to_board(uv) - kit.PEGS_MM[peg]
    keep = np.hypot(d[:, 0], d[:, 1]) <= radius_mm
    return vv.ravel()[keep], uu.ravel()[keep], d[keep]


def _fit_block(d: np.ndarray, top: np.ndarray, hidden: np.ndarray, low: np.ndarray, cfg):
    """Centre offset (2,) and yaw of the block whose top pixels are ``top`` (offsets ``d`` from
    the peg). ``hidden``: pixels that may hide block top; ``low``: pixels seen below it."""
    r = np.hypot(d[:, 0], d[:, 1])
    ring = r >= kit.BLOCK_HOLE_RADIUS_MM
    # Coarse yaw: the template that covers the most top pixels and the fewest seen-low ones.
    sub = slice(None, None, 2)
    inside = (_outside(d[sub], _YAW_GRID) <= 0) & ring[sub]
    score = (inside & top[sub]).sum(axis=1) - (inside & low[sub]).sum(axis=1)
    yaw = float(_YAW_GRID[int(np.argmax(score))])
    c = np.zeros(2)
    for k in range(cfg.refine_iterations):
        margin = 0.8 if k < 2 else 0.4
        rel = d - c
        out = _outside(rel, yaw)
        r_c = np.hypot(rel[:, 0], rel[:, 1])
        model = (out <= 0) & (r_c >= kit.BLOCK_HOLE_RADIUS_MM)
        keep = (top & (out <= margin)) | (hidden & model)
        if keep.sum() < 20:
            return None
        c = d[keep].mean(axis=0)
        z = (d[keep, 0] - c[0]) + 1j * (d[keep, 1] - c[1])
        m3 = complex(np.sum(z**3))
        yaw = (math.atan2((m3 / _M3_REF).imag, (m3 / _M3_REF).real) / 3.0) % TWO_THIRDS_PI
    # Last, the yaw from seen pixels only (hidden ones neither help nor hurt): the template
    # turned about the fitted centre that covers the most top and the fewest low pixels.
    near = np.abs(_outside(d - c, yaw)) < 1.0
    rel = (d - c)[near]
    grid = yaw + _YAW_FINE
    out = _outside(rel, grid) <= 0
    score = (out & top[near]).sum(axis=1) - (out & low[near]).sum(axis=1)
    best = np.flatnonzero(score == score.max())
    return c, float(np.mean(grid[best])) % TWO_THIRDS_PI


def locate_blocks(
    height: np.ndarray, fit: BoardFit, cfg: PerceptionConfig | None = None
) -> tuple[list[SeenBlock], tuple[int, ...]]:
    """Blocks sitting on pegs (ids unassigned, -1) and the pegs too hidden to tell."""
    cfg = cfg or PerceptionConfig()
    lo, hi = cfg.block_band_mm
    blocks, occluded = [], []
    r_roi = kit.BLOCK_CIRCUMRADIUS_MM + cfg.seat_radius_mm + 0.3  # an off-centre block's corners
    for peg in range(kit.N_PEGS):
        roi = _roi(fit, peg, r_roi, height.shape)
        if roi is None:
            occluded.append(peg)
            continue
        vv, uu, d = roi
        h = height[vv, uu]
        seen = np.isfinite(h)
        with np.errstate(invalid="ignore"):
            top = seen & (h >= lo) & (h <= hi)
            low = seen & (h < lo)
            hidden = ~seen | (h > hi)
        r = np.hypot(d[:, 0], d[:, 1])
        ann = (r >= cfg.annulus_mm[0]) & (r <= cfg.annulus_mm[1])
        known = (top | low) & ann
        if known.sum() < cfg.min_seen_fraction * ann.sum():
            occluded.append(peg)
            continue
        if (top & ann).sum() < cfg.block_fraction * known.sum():
            continue
        res = _fit_block(d, top, hidden, low, cfg)
        if res is None or float(np.hypot(*res[0])) > cfg.seat_radius_mm:
            continue
        (dx, dy), yaw = res
        x, y = kit.PEGS_MM[peg] + (dx, dy)
        blocks.append(SeenBlock(-1, peg, float(x), float(y), float(yaw)))
    return blocks, tuple(occluded)


def perceive_frame(
    rgb: np.ndarray | None,
    height: np.ndarray,
    prior: np.ndarray,
    cfg: PerceptionConfig | None = None,
) -> VisionObservation:
    """Pegs and blocks of one RGB-D frame, block ids unassigned (-1). Raises
    ``PerceptionError`` (``BoardNotFound``, ``FitResidualTooHigh``) instead of guessing."""
    cfg = cfg or PerceptionConfig()
    height = np.asarray(height)
    if height.ndim != 2 or height.dtype.kind != "f":
        raise PerceptionError(
            f"height image must be (H, W) float, got {height.shape} {height.dtype}"
        )
    if rgb is not None and tuple(rgb.shape[:2]) != tuple(height.shape):
        raise PerceptionError(f"rgb {rgb.shape[:2]} and height {height.shape} are not aligned")
    fit = locate_board(height, prior, cfg)
    pegs = kit.PEGS_MM.copy()
    seen = list(fit.pegs_seen)
    if seen:
        pegs[seen] = fit.px_to_board(fit.pegs_px[seen])
    blocks, occluded = locate_blocks(height, fit, cfg)
    return VisionObservation(pegs, blocks, fit, occluded)


# --- block ids ------------------------------------------------------------------------------------
@dataclass
class BlockTracker:
    """Keeps block ids stable over a trial from frame to frame.

    - First frame: ids 0, 1, ... in ascending order of the pegs the blocks sit on (the
      simulator's convention: block i starts on left peg i).
    - Later frames: a block on a peg where an id was last seen keeps that id. A block on a peg
      where none was seen takes the missing id that disappeared most recently (the block the
      tool picked since), nearest first on ties; with no id missing it gets a new one.
    - An id whose peg is occluded in this frame is reported with its last pose, ``stale=True``.
      An id neither seen nor occluded is in transit (or lost) and is not reported.
    """

    last: dict[int, SeenBlock] = field(default_factory=dict)  # id -> last seen pose
    last_frame: dict[int, int] = field(default_factory=dict)  # id -> frame index last seen
    frame: int = 0

    def assign(self, obs: VisionObservation) -> VisionObservation:
        self.frame += 1
        found = sorted(obs.blocks, key=lambda b: b.peg_id)
        out: list[SeenBlock] = []
        if not self.last:
            out = [_with_id(b, i) for i, b in enumerate(found)]
        else:
            by_peg = {b.peg_id: i for i, b in self.last.items()}
            fresh = []
            for b in found:
                i = by_peg.get(b.peg_id)
                (out.append(_with_id(b, i)) if i is not None else fresh.append(b))
            taken = {b.block_id for b in out}
            missing = [
                i
                for i in self.last
                if i not in taken and self.last[i].peg_id not in obs.occluded_pegs
            ]
            for b in fresh:
                if missing:
                    missing.sort(
                        key=lambda i: (
                            -self.last_frame[i],
                            math.hypot(b.x - self.last[i].x, b.y - self.last[i].y),
                        )
                    )
                    i = missing.pop(0)
                else:
                    i = max([*self.last, *taken], default=-1) + 1
                out.append(_with_id(b, i))
                taken.add(i)
            for i, b in self.last.items():
                if i not in taken and b.peg_id in obs.occluded_pegs:
                    out.append(SeenBlock(i, b.peg_id, b.x, b.y, b.yaw, stale=True))
        for b in out:
            if not b.stale:
                self.last[b.block_id] = b
                self.last_frame[b.block_id] = self.frame
        # A block seen on a peg leaves that peg for any other id remembered there.
        seen_pegs = {b.peg_id: b.block_id for b in out if not b.stale}
        for i, b in list(self.last.items()):
            if b.peg_id in seen_pegs and seen_pegs[b.peg_id] != i:
                self.last[i] = SeenBlock(i, None, b.x, b.y, b.yaw)
        return VisionObservation(
            obs.pegs, sorted(out, key=lambda b: b.block_id), obs.fit, obs.occluded_pegs
        )


def _with_id(b: SeenBlock, i: int) -> SeenBlock:
    return SeenBlock(i, b.peg_id, b.x, b.y, b.yaw, b.stale)


class VisionPerceiver:
    """The trial runner's ``perceive()`` from an RGB-D camera: one frame, localised, ids tracked.

    ``camera.read()`` must give frames with a ``height`` image. A refused frame is retried on
    the next ``retries`` frames (``clock`` waits one camera period between tries) before the
    ``PerceptionError`` is raised. ``prior`` is the nominal or registered board->pixel mapping.
    """

    def __init__(
        self,
        camera,
        prior: np.ndarray,
        clock=None,
        cfg: PerceptionConfig | None = None,
        retries: int = 2,
        period_s: float = 1.0 / 30.0,
    ) -> None:
        self.camera, self.prior, self.clock = camera, np.asarray(prior, dtype=float), clock
        self.cfg = cfg or PerceptionConfig()
        self.retries, self.period_s = retries, period_s
        self.tracker = BlockTracker()
        self.refusals: list[str] = []

    def __call__(self) -> VisionObservation:
        for attempt in range(self.retries + 1):
            f = self.camera.read()
            if getattr(f, "height", None) is None:
                raise PerceptionError("the camera's frames carry no height image")
            try:
                return self.tracker.assign(perceive_frame(f.rgb, f.height, self.prior, self.cfg))
            except PerceptionError as e:
                self.refusals.append(str(e))
                if attempt == self.retries or self.clock is None:
                    raise
                self.clock.sleep(self.period_s)
        raise AssertionError("unreachable")
