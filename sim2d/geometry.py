"""Geometry of the Berkeley FLS peg-transfer kit, in millimetres and radians.

Numbers are read off the kit's public 3-D models (docs/WORLD.md). The board frame is the
robot base frame: x to the right along the long side, y up along the short side, origin at the
board's lower-left corner.
"""

from __future__ import annotations

import math

import numpy as np

BOARD_W_MM = 101.4
BOARD_H_MM = 63.0

PEG_RADIUS_MM = 2.05  # the paper says 2.25; the 3-D model says 2.05
PEG_HEIGHT_MM = 23.5

# Left group: a 2x3 grid. Right group: a stretched hexagon around (76.05, 31.5).
PEGS_MM = np.array(
    [
        (12.5, 13.75),
        (12.5, 31.5),
        (12.5, 49.25),
        (41.7, 13.75),
        (41.7, 31.5),
        (41.7, 49.25),
        (76.05, 5.95),
        (59.2, 20.55),
        (92.9, 20.55),
        (59.2, 42.45),
        (92.9, 42.45),
        (76.05, 57.05),
    ],
    dtype=float,
)
LEFT_PEGS = tuple(range(6))
RIGHT_PEGS = tuple(range(6, 12))
N_PEGS = len(PEGS_MM)

BLOCK_SIDE_MM = 19.4
BLOCK_CIRCUMRADIUS_MM = BLOCK_SIDE_MM / math.sqrt(3.0)  # 11.2
BLOCK_INRADIUS_MM = BLOCK_CIRCUMRADIUS_MM / 2.0  # 5.6
BLOCK_HEIGHT_MM = 15.0
BLOCK_HOLE_RADIUS_MM = 4.5
GRASP_RADIUS_MM = 5.05  # grasp points: on each wall, midway between hole and outer face
N_BLOCKS = 6

# Success criteria (named so tests and the judge share them). Where each number comes from is
# written out in docs/WORLD.md; the measured ones are the kit's, the estimated ones are marked.
WALL_THICKNESS_MM = BLOCK_INRADIUS_MM - BLOCK_HOLE_RADIUS_MM  # 1.1 at the middle of a wall
HOLE_CLEARANCE_MM = BLOCK_HOLE_RADIUS_MM - PEG_RADIUS_MM  # 2.45: how far a block slides on its peg
JAW_SPAN_MM = 5.2  # estimate: finger inner faces of the 65-deg-open jaws, at the wall's top
JAW_FINGER_HALF_WIDTH_MM = 0.5  # estimate: half the width of one finger, across the jaw plane
PEG_CHAMFER_MM = 0.5  # estimate: a hole edge landing this far onto the peg's top slides down
# Pick, along the wall normal: the open jaws leave (span - wall) / 2 of slack on each side of the
# wall, and a finger that lands against a face drags the block (free to slide the hole's
# clearance on its peg) into the jaws as they close.
PICK_TOL_NORMAL_MM = (JAW_SPAN_MM - WALL_THICKNESS_MM) / 2.0 + HOLE_CLEARANCE_MM  # 4.5
# Pick, along the wall: the inner finger must drop into the hole, not onto the block's top.
PICK_TOL_ALONG_MM = BLOCK_HOLE_RADIUS_MM - JAW_FINGER_HALF_WIDTH_MM  # 4.0
PICK_TOL_ROLL_RAD = math.radians(25.0)  # jaws must be roughly across the wall
# Place: the hole clears the peg by 2.45 mm; a hole edge that lands on the peg's chamfered top
# slides down it, so a hole centre within clearance + chamfer of the peg axis seats.
PLACE_TOL_MM = HOLE_CLEARANCE_MM + PEG_CHAMFER_MM  # 2.95


def rot(theta: float) -> np.ndarray:
    """2x2 rotation matrix."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def wrap_half_turn(angle: float) -> float:
    """Wrap an angle to [-pi/2, pi/2): jaws are symmetric under a half turn."""
    return (angle + math.pi / 2) % math.pi - math.pi / 2


def block_vertices(x: float, y: float, yaw: float) -> np.ndarray:
    """The triangle's three corners (3, 2). At yaw 0 one corner points along +y."""
    angles = yaw + math.pi / 2 + np.arange(3) * 2 * math.pi / 3
    return np.stack(
        [x + BLOCK_CIRCUMRADIUS_MM * np.cos(angles), y + BLOCK_CIRCUMRADIUS_MM * np.sin(angles)],
        axis=1,
    )


def wall_normals(yaw: float) -> np.ndarray:
    """Outward unit normals (3) of the walls, as angles: opposite each corner."""
    return yaw - math.pi / 2 + np.arange(3) * 2 * math.pi / 3


def grasp_points(x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Grasp points on the three walls (3, 2) and the jaw roll for each (3,).

    The jaws straddle the wall, so they open along the wall normal: the jaw roll is the normal's
    angle, wrapped to a half turn.
    """
    normals = wall_normals(yaw)
    pts = np.stack(
        [x + GRASP_RADIUS_MM * np.cos(normals), y + GRASP_RADIUS_MM * np.sin(normals)], axis=1
    )
    rolls = np.array([wrap_half_turn(a) for a in normals])
    return pts, rolls


def grasp_error(
    tip_xy: np.ndarray, block_xy: np.ndarray, block_yaw: float, wall: int
) -> tuple[float, float]:
    """(normal, along) offset of the tip from grasp point ``wall`` in the wall's frame (mm)."""
    normal = wall_normals(block_yaw)[wall]
    pts, _ = grasp_points(float(block_xy[0]), float(block_xy[1]), block_yaw)
    d = np.asarray(tip_xy, dtype=float) - pts[wall]
    n = np.array([math.cos(normal), math.sin(normal)])
    t = np.array([-n[1], n[0]])
    return float(d @ n), float(d @ t)


def pick_ok(
    tip_xy: np.ndarray, tip_roll: float, block_xy: np.ndarray, block_yaw: float
) -> int | None:
    """The wall the closing jaws would grasp, or None if they would miss every wall."""
    _, rolls = grasp_points(float(block_xy[0]), float(block_xy[1]), block_yaw)
    for wall in range(3):
        dn, dt = grasp_error(tip_xy, block_xy, block_yaw, wall)
        droll = abs(wrap_half_turn(tip_roll - rolls[wall]))
        if (
            abs(dn) <= PICK_TOL_NORMAL_MM
            and abs(dt) <= PICK_TOL_ALONG_MM
            and droll <= PICK_TOL_ROLL_RAD
        ):
            return wall
    return None


def point_in_triangle(p: np.ndarray, tri: np.ndarray) -> bool:
    """Whether point p (2,) lies inside triangle tri (3, 2)."""
    s = []
    for i in range(3):
        a, b = tri[i], tri[(i + 1) % 3]
        s.append((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]))
    return all(v >= 0 for v in s) or all(v <= 0 for v in s)


def place_outcome(hole_xy: np.ndarray, block_yaw: float, peg_xy: np.ndarray) -> str:
    """What a dropped block does: "on_peg" if the hole seats, "on_peg_top" if the block's body
    lands on the peg (it rests tilted on top of it), "on_board" otherwise."""
    d = float(np.linalg.norm(np.asarray(hole_xy) - np.asarray(peg_xy)))
    if d <= PLACE_TOL_MM:
        return "on_peg"
    tri = block_vertices(float(hole_xy[0]), float(hole_xy[1]), block_yaw)
    if d < BLOCK_CIRCUMRADIUS_MM + PEG_RADIUS_MM and (
        point_in_triangle(np.asarray(peg_xy, dtype=float), tri)
        or d < BLOCK_INRADIUS_MM + PEG_RADIUS_MM
    ):
        return "on_peg_top"
    return "on_board"


def nearest_peg(xy: np.ndarray) -> tuple[int, float]:
    """Index of and distance to the peg nearest to xy."""
    d = np.linalg.norm(PEGS_MM - np.asarray(xy, dtype=float)[None, :], axis=1)
    i = int(np.argmin(d))
    return i, float(d[i])


def triangles_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two triangles (3, 2) intersect (separating-axis test on their edge normals)."""
    for tri in (a, b):
        for i in range(3):
            e = tri[(i + 1) % 3] - tri[i]
            axis = np.array([-e[1], e[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() <= pb.min() or pb.max() <= pa.min():
                return False
    return True


def random_block_yaws(
    rng: np.random.Generator,
    pegs: tuple[int, ...] | list[int],
    occupied: dict[int, float] | None = None,
    tries: int = 200,
) -> dict[int, float]:
    """Random yaws for blocks on ``pegs`` such that no two blocks (nor any block already on
    ``occupied`` pegs) overlap. Yaw is drawn uniformly over the triangle's 120 deg symmetry."""
    placed: dict[int, float] = dict(occupied or {})
    out: dict[int, float] = {}
    for p in pegs:
        for _ in range(tries):
            yaw = float(rng.uniform(0.0, 2.0 * math.pi / 3.0))
            tri = block_vertices(*PEGS_MM[p], yaw)
            if not any(
                triangles_overlap(tri, block_vertices(*PEGS_MM[q], y)) for q, y in placed.items()
            ):
                break
        placed[p] = yaw
        out[p] = yaw
    return out
