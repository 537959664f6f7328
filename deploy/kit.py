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
