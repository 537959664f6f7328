"""The full-frame tool detector on simulator frames: where it finds the tip, and when it refuses."""

from __future__ import annotations

import math

import numpy as np
import pytest

import sim2d
from deploy.vision.tool_tip import ToolTipConfig, locate_tool_tip
from sim2d.world import Pose, Stage

PX_PER_MM = 7.5


def frame_with_tool(seed: int, x: float, y: float, roll: float, jaw_open: bool):
    """A rendered frame (the episode's random look) and the true tip's pixel."""
    w = sim2d.PegWorld("A", seed=seed)
    Stage(w).teleport_tool(Pose(x, y, roll), down=False, jaw_open=jaw_open)
    a = w.judge.camera_affine()
    tip = w.judge.tip_pose()
    return w.render(), a[:, :2] @ np.array([tip.x, tip.y]) + a[:, 2]


def test_finds_the_tip_within_a_millimetre_or_two_over_looks_and_rolls() -> None:
    rng = np.random.default_rng(3)
    errors, missed = [], 0
    for i in range(40):
        x, y = rng.uniform(5.0, 100.0), rng.uniform(0.0, 60.0)  # the pegs' area and around it
        rgb, truth = frame_with_tool(500 + i, x, y, rng.uniform(-1.5, 1.5), bool(i % 2))
        det = locate_tool_tip(rgb, PX_PER_MM)
        if det is None:
            missed += 1
            continue
        errors.append(np.linalg.norm(det.uv - truth) / PX_PER_MM)
        assert abs(np.linalg.norm(det.axis) - 1) < 1e-9
    assert missed <= 2
    assert np.mean(errors) < 1.0 and np.max(errors) < 3.5


def test_axis_points_to_where_the_tool_leaves_the_frame() -> None:
    rgb, truth = frame_with_tool(9, 40.0, 20.0, 0.2, True)
    det = locate_tool_tip(rgb, PX_PER_MM)
    assert det is not None
    # sim2d's shaft runs towards +y (up the image) and +x: the base is up and to the right
    assert det.axis[1] < -0.8 and det.axis[0] > 0.2


def test_no_tool_in_view_is_none() -> None:
    rgb, _ = frame_with_tool(4, 400.0, 20.0, 0.0, True)  # tool far off the frame
    assert locate_tool_tip(rgb, PX_PER_MM) is None
    assert locate_tool_tip(np.zeros((544, 832, 3), np.uint8), PX_PER_MM) is None
    grey = np.full((544, 832, 3), 150, np.uint8)  # a washed-out frame is not a tool
    assert locate_tool_tip(grey, PX_PER_MM) is None


def test_a_grey_blob_that_does_not_reach_the_edge_is_not_a_tool() -> None:
    rgb = np.zeros((544, 832, 3), np.uint8)
    rgb[...] = (168, 38, 36)
    rgb[200:260, 300:330] = (150, 152, 158)  # grey, tool-sized, inside the frame
    assert locate_tool_tip(rgb, PX_PER_MM) is None


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="uint8"):
        locate_tool_tip(np.zeros((10, 10), np.uint8), PX_PER_MM)
    with pytest.raises(ValueError, match="px_per_mm"):
        locate_tool_tip(np.zeros((10, 10, 3), np.uint8), math.nan)
    with pytest.raises(ValueError, match="sat_max"):
        ToolTipConfig(sat_max=300)
    with pytest.raises(ValueError, match="full_fraction"):
        ToolTipConfig(full_fraction=1.5)


def test_the_tool_tip_command_on_a_saved_frame(tmp_path, capsys) -> None:
    import json

    import cv2

    from deploy.cli import main

    rgb, truth = frame_with_tool(21, 45.0, 25.0, 0.3, True)
    frame = tmp_path / "frame.png"
    cv2.imwrite(str(frame), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    out, js = tmp_path / "overlay.png", tmp_path / "tip.json"
    assert main(["tool-tip", str(frame), "--out", str(out), "--json", str(js)]) == 0
    assert "tip pixel" in capsys.readouterr().out
    r = json.loads(js.read_text())
    assert r["found"] and np.linalg.norm(np.array(r["tip_px"]) - truth) < 3.5 * PX_PER_MM
    drawn = cv2.imread(str(out))
    assert drawn.shape == rgb.shape and (drawn != cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)).any()
    empty = tmp_path / "empty.png"
    cv2.imwrite(str(empty), np.zeros((544, 832, 3), np.uint8))
    assert main(["tool-tip", str(empty), "--json", "-"]) == 0
    assert json.loads(capsys.readouterr().out)["found"] is False
    (tmp_path / "junk.png").write_bytes(b"not an image")
    assert main(["tool-tip", str(tmp_path / "junk.png")]) == 1
    assert "not an image" in capsys.readouterr().err
