"""The board's frame on the PSM from three touched corners (`ivs-deploy dvrk-config`)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from deploy.cli import main
from deploy.core.kit import BOARD_H_MM, BOARD_W_MM
from deploy.robot.board_frame import board_frame
from deploy.robot.dvrk_connection import DvrkConfig, dvrk_config_toml, load_dvrk_config


def _touches(rng, theta: float, mirrored: bool, noise_mm: float):
    """Where a tip touching the three corners reads on a PSM whose board frame is known."""
    r = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    if mirrored:
        r = r @ np.diag([1.0, -1.0])
    origin, z = rng.uniform(-0.1, 0.1, 2), rng.uniform(-0.13, -0.09)

    def at(x_mm: float, y_mm: float) -> np.ndarray:
        xy = origin + 1e-3 * (r @ np.array([x_mm, y_mm]))
        return np.r_[xy, z] + 1e-3 * rng.normal(0.0, noise_mm, 3)

    return r, origin, (at(0, 0), at(BOARD_W_MM, 0), at(0, BOARD_H_MM))


@pytest.mark.parametrize("mirrored", [False, True])
def test_the_frame_is_recovered_from_noisy_touches(mirrored: bool) -> None:
    rng = np.random.default_rng(4)
    for _ in range(20):
        r, origin, touches = _touches(rng, rng.uniform(-math.pi, math.pi), mirrored, 0.2)
        f = board_frame(*touches)
        axes = np.array(f.axes)
        np.testing.assert_allclose(axes.T @ axes, np.eye(2), atol=1e-12)  # PsmMapping's inverse
        assert np.sign(np.linalg.det(axes)) == np.sign(np.linalg.det(r))
        err_deg = math.degrees(math.acos(np.clip((np.trace(axes.T @ r)) / 2, -1, 1)))
        assert err_deg < 0.5 and np.linalg.norm(np.array(f.origin_m) - origin) < 0.6e-3
        # a board point lands within a millimetre of where it really is, across the board
        far = np.array([BOARD_W_MM, BOARD_H_MM])
        got = np.array(f.origin_m) + 1e-3 * axes @ far
        assert np.linalg.norm(got - (origin + 1e-3 * r @ far)) < 1e-3


def test_wrong_touches_are_refused_naming_why() -> None:
    rng = np.random.default_rng(5)
    _, _, (o, px, py) = _touches(rng, 0.3, False, 0.0)
    with pytest.raises(ValueError, match="touch the origin, then the corner along x"):
        board_frame(o, py, px)  # x and y swapped: 63 x 101.4 mm
    with pytest.raises(ValueError, match="coincide"):
        board_frame(o, o, py)
    with pytest.raises(ValueError, match="finite"):
        board_frame(o, px, [np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="more than 1 m"):
        board_frame(o, px, [5.0, 0.0, 0.0])
    skew = o + (py - o) * 0 + np.r_[1e-3 * np.array([20.0, 60.0]), 0.0]  # 63 mm, but not square
    with pytest.raises(ValueError, match="not 90"):
        board_frame(o, o + np.r_[0.1014, 0.0, 0.0], skew)


def test_the_toml_reads_back_to_the_same_config(tmp_path: Path) -> None:
    cfg = DvrkConfig(arm="PSM2", origin_m=(-0.05, 0.02), axes=((0.0, -1.0), (1.0, 0.0)))
    p = tmp_path / "psm.toml"
    p.write_text(dvrk_config_toml(cfg))
    assert load_dvrk_config(p) == cfg


def test_the_command_writes_a_config_the_adapter_reads(tmp_path: Path, capsys) -> None:
    rng = np.random.default_rng(6)
    r, origin, (o, px, py) = _touches(rng, 0.7, False, 0.1)
    base = tmp_path / "base.toml"
    base.write_text(dvrk_config_toml(DvrkConfig(arm="PSM2", z_grasp_m=-0.12)))
    out = tmp_path / "psm.toml"
    argv = ["dvrk-config", "--origin", *map(str, o), "--along-x", *map(str, px),
            "--along-y", *map(str, py), "--base", str(base), "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    cfg = load_dvrk_config(out)
    assert cfg.arm == "PSM2" and cfg.z_grasp_m == -0.12  # the base's other fields are kept
    assert np.linalg.norm(np.array(cfg.origin_m) - origin) < 0.5e-3
    assert "squareness off" in capsys.readouterr().out
    bad = ["dvrk-config", "--origin", *map(str, o), "--along-x", *map(str, py),
           "--along-y", *map(str, px), "--out", str(tmp_path / "bad.toml")]  # fmt: skip
    assert main(bad) == 2 and not (tmp_path / "bad.toml").exists()
    assert "touch the origin" in capsys.readouterr().err
