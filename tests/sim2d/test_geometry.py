"""Geometry and success criteria of the FLS kit."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sim2d import geometry as g


def test_board_layout_matches_the_kit():
    assert g.PEGS_MM.shape == (12, 2)
    assert np.all(g.PEGS_MM[:, 0] > 0) and np.all(g.PEGS_MM[:, 0] < g.BOARD_W_MM)
    assert np.all(g.PEGS_MM[:, 1] > 0) and np.all(g.PEGS_MM[:, 1] < g.BOARD_H_MM)
    hexagon = g.PEGS_MM[6:]
    assert np.allclose(hexagon.mean(axis=0), (76.05, 31.5), atol=1e-9)
    assert math.isclose(g.BLOCK_CIRCUMRADIUS_MM, 11.2, abs_tol=0.01)
    assert math.isclose(g.BLOCK_INRADIUS_MM, 5.6, abs_tol=0.01)
    # The place tolerance is the hole's clearance plus the peg top's chamfer, no more.
    assert g.PLACE_TOL_MM == g.BLOCK_HOLE_RADIUS_MM - g.PEG_RADIUS_MM + g.PEG_CHAMFER_MM
    assert g.PEG_CHAMFER_MM < g.PEG_RADIUS_MM
    # A grasp must leave the inner finger inside the hole.
    assert g.PICK_TOL_ALONG_MM < g.BLOCK_HOLE_RADIUS_MM


@given(st.floats(0, 100), st.floats(0, 60), st.floats(-10, 10))
def test_grasp_points_lie_on_the_walls(x, y, yaw):
    pts, rolls = g.grasp_points(x, y, yaw)
    d = np.hypot(pts[:, 0] - x, pts[:, 1] - y)
    assert np.allclose(d, g.GRASP_RADIUS_MM)
    assert np.all(d > g.BLOCK_HOLE_RADIUS_MM) and np.all(d < g.BLOCK_INRADIUS_MM)
    assert np.all(np.abs(rolls) <= math.pi / 2 + 1e-9)
    for wall in range(3):
        dn, dt = g.grasp_error(pts[wall], np.array([x, y]), yaw, wall)
        assert abs(dn) < 1e-9 and abs(dt) < 1e-9


@pytest.mark.parametrize("wall", [0, 1, 2])
def test_pick_tolerance_at_and_just_beyond(wall):
    x, y, yaw = 30.0, 20.0, 0.3
    pts, rolls = g.grasp_points(x, y, yaw)
    normal = g.wall_normals(yaw)[wall]
    n = np.array([math.cos(normal), math.sin(normal)])
    t = np.array([-n[1], n[0]])
    c = np.array([x, y])
    eps = 1e-3
    assert g.pick_ok(pts[wall] + (g.PICK_TOL_NORMAL_MM - eps) * n, rolls[wall], c, yaw) == wall
    assert g.pick_ok(pts[wall] + (g.PICK_TOL_NORMAL_MM + 0.05) * n, rolls[wall], c, yaw) is None
    assert g.pick_ok(pts[wall] + (g.PICK_TOL_ALONG_MM - eps) * t, rolls[wall], c, yaw) == wall
    assert g.pick_ok(pts[wall] + (g.PICK_TOL_ALONG_MM + 0.05) * t, rolls[wall], c, yaw) is None
    # Jaws turned away from the wall do not grasp it.
    assert g.pick_ok(pts[wall], rolls[wall] + g.PICK_TOL_ROLL_RAD + 0.05, c, yaw) is None


@given(st.floats(0, 2 * math.pi), st.floats(0, 2 * math.pi))
def test_place_tolerance_at_and_just_beyond(direction, yaw):
    peg = g.PEGS_MM[7]
    u = np.array([math.cos(direction), math.sin(direction)])
    assert g.place_outcome(peg + (g.PLACE_TOL_MM - 1e-3) * u, yaw, peg) == "on_peg"
    assert g.place_outcome(peg + (g.PLACE_TOL_MM + 0.02) * u, yaw, peg) == "on_peg_top"
    assert g.place_outcome(peg + 20.0 * u, yaw, peg) == "on_board"


def test_random_yaws_never_overlap():
    rng = np.random.default_rng(0)
    for _ in range(20):
        yaws = g.random_block_yaws(rng, g.LEFT_PEGS)
        tris = [g.block_vertices(*g.PEGS_MM[p], y) for p, y in yaws.items()]
        for i in range(len(tris)):
            for j in range(i + 1, len(tris)):
                assert not g.triangles_overlap(tris[i], tris[j])
