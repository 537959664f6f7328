"""The kit's facts have one home on the deploy side; the simulator's copy must agree with it."""

from __future__ import annotations

import numpy as np

import collect.dvrk_backend
import collect.protocol
import deploy.policy.coarse
from deploy.core import kit
from sim2d import geometry


def test_simulator_copy_agrees_with_deploy_kit() -> None:
    np.testing.assert_array_equal(kit.PEGS_MM, geometry.PEGS_MM)
    assert (kit.BOARD_W_MM, kit.BOARD_H_MM) == (geometry.BOARD_W_MM, geometry.BOARD_H_MM)
    assert kit.GRASP_RADIUS_MM == geometry.GRASP_RADIUS_MM
    assert (kit.LEFT_PEGS, kit.RIGHT_PEGS, kit.N_PEGS) == (
        geometry.LEFT_PEGS,
        geometry.RIGHT_PEGS,
        geometry.N_PEGS,
    )


def test_deploy_and_collect_use_the_one_table() -> None:
    assert deploy.core.kit.PEGS_MM is kit.PEGS_MM
    assert collect.protocol.N_PEGS == kit.N_PEGS
    recorder_pegs = np.array(collect.dvrk_backend.DvrkRecorderConfig().pegs_mm)
    np.testing.assert_array_equal(recorder_pegs, kit.PEGS_MM)
    assert not kit.PEGS_MM.flags.writeable


def test_block_and_peg_solids_agree() -> None:
    for name in (
        "PEG_RADIUS_MM",
        "PEG_HEIGHT_MM",
        "BLOCK_SIDE_MM",
        "BLOCK_INRADIUS_MM",
        "BLOCK_HEIGHT_MM",
        "BLOCK_HOLE_RADIUS_MM",
    ):
        assert getattr(kit, name) == getattr(geometry, name), name
    assert abs(kit.BLOCK_CIRCUMRADIUS_MM - geometry.BLOCK_CIRCUMRADIUS_MM) < 1e-12
