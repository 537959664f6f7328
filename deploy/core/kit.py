"""The Berkeley FLS peg-transfer kit as the deploy and collect packages see it, in millimetres.

This is the one table of the kit's facts outside the simulator. ``sim2d`` (which imports none of
our packages) keeps its own copy in ``sim2d/geometry.py``; ``tests/deploy/test_kit.py`` checks
that the two agree. Numbers are read off the kit's public 3-D models.

Board frame: x to the right along the long side, y up along the short side, origin at the
board's lower-left corner. On the dVRK the board frame is registered to the robot base frame
(docs/DEPLOY.md). Peg ids: 0..5 the left 2x3 grid, 6..11 the right stretched hexagon.
"""

from __future__ import annotations

import numpy as np

BOARD_W_MM = 101.4  # board size along x
BOARD_H_MM = 63.0  # board size along y

# Peg centres (x, y): left group a 2x3 grid, right group a stretched hexagon around (76.05, 31.5).
PEGS_MM = np.array(
    [
        (12.5, 13.75), (12.5, 31.5), (12.5, 49.25), (41.7, 13.75), (41.7, 31.5), (41.7, 49.25),
        (76.05, 5.95), (59.2, 20.55), (92.9, 20.55), (59.2, 42.45), (92.9, 42.45), (76.05, 57.05),
    ],
    dtype=float,
)  # fmt: skip
PEGS_MM.setflags(write=False)
N_PEGS = len(PEGS_MM)
LEFT_PEGS = tuple(range(6))
RIGHT_PEGS = tuple(range(6, 12))

GRASP_RADIUS_MM = 5.05  # grasp points: on each block wall, 5 mm from the block centre
N_WALLS = 3  # the block is a triangular prism

PEG_RADIUS_MM = 2.05  # the paper says 2.25; the kit's 3-D model says 2.05
PEG_HEIGHT_MM = 23.5  # above the board
# Block: a triangular prism with a round hole through its centre; at yaw 0 a corner points +y.
BLOCK_SIDE_MM = 19.4
BLOCK_CIRCUMRADIUS_MM = BLOCK_SIDE_MM / 3**0.5  # 11.2: centre to corner
BLOCK_INRADIUS_MM = BLOCK_CIRCUMRADIUS_MM / 2.0  # 5.6: centre to the middle of a wall
BLOCK_HEIGHT_MM = 15.0  # its top above the board when it rests on the board or sits on a peg
BLOCK_HOLE_RADIUS_MM = 4.5
