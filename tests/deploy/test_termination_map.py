"""scripts/termination_map.py on the committed regression model: a tiny grid, one scene."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from pictures import picture

pytest.importorskip("onnxruntime")

ROOT = Path(__file__).resolve().parents[2]


def test_termination_map_counts_and_picture(tmp_path: Path, assets_dir: Path) -> None:
    out = tmp_path / "tm"
    cmd = [sys.executable, str(ROOT / "scripts/termination_map.py"),
           "--model", str(assets_dir / "regress_A_k4.onnx"), "--scenes", "1", "--reach", "2",
           "--out", str(out), "--no-progress"]  # fmt: skip
    subprocess.run(cmd, check=True, cwd=ROOT, capture_output=True)
    s = json.loads((out / "termination_map.json").read_text())
    assert s["cells"] == 25 and s["grid_mm"] == [-2.0, 2.0, 1.0]
    # within 2 mm of the grasp point the jaws always grasp, so no cell can be a false stop
    assert s["grasp_cells"] == 25 and s["false_stops"] == 0
    assert s["terminate"] == s["terminate_where_grasp"] <= 25
    picture(out / "termination_map.png")


def test_termination_map_refuses_bad_arguments(tmp_path: Path, assets_dir: Path) -> None:
    cmd = [sys.executable, str(ROOT / "scripts/termination_map.py"),
           "--model", str(assets_dir / "regress_A_k4.onnx"), "--scenes", "0"]  # fmt: skip
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "--scenes" in r.stderr
