"""`ivs-deploy camera-config`: the world->pixel affine from clicked points, written as a camera
config the cameras read."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from deploy.cli import main
from deploy.vision.camera import load_camera_config

TRUE = np.array([[7.4, 0.3, 40.0], [-0.2, -7.6, 520.0]])  # px per mm, turned a little, y flipped


def _points(rng, n: int, noise_px: float) -> np.ndarray:
    xy = rng.uniform([0, 0], [101.4, 63.0], (n, 2))
    uv = xy @ TRUE[:, :2].T + TRUE[:, 2] + rng.normal(0, noise_px, (n, 2))
    return np.hstack([xy, uv])


def test_the_fit_reads_back_and_reports_its_residual(tmp_path: Path, capsys) -> None:
    pts = _points(np.random.default_rng(1), 12, 0.5)
    csv = tmp_path / "points.csv"
    csv.write_text("x_mm,y_mm,u_px,v_px\n" + "\n".join(",".join(map(str, r)) for r in pts))
    out = tmp_path / "camera.toml"
    assert main(["camera-config", str(csv), "--out", str(out), "--json", "-"]) == 0
    r = json.loads(capsys.readouterr().out)
    cfg = load_camera_config(out)
    np.testing.assert_allclose(np.array(cfg.affine), TRUE, atol=0.5)
    assert 0.2 < r["rms_px"] < 1.0 and abs(r["px_per_mm"] - 7.5) < 0.2 and r["points"] == 12


def test_bad_point_files_are_one_line_errors(tmp_path: Path, capsys) -> None:
    pts = _points(np.random.default_rng(2), 3, 0.0)
    few = tmp_path / "few.csv"
    few.write_text("\n".join(",".join(map(str, r)) for r in pts))
    line = tmp_path / "line.csv"
    line.write_text("\n".join(f"{x},{x},{7.5 * x},{7.5 * x}" for x in (0.0, 10.0, 20.0, 30.0)))
    junk = tmp_path / "junk.csv"
    junk.write_text("x,y,u,v\n1,2,3,four\n")
    for path, why in ((few, "at least 4"), (line, "on a line"), (junk, "junk.csv:2")):
        assert main(["camera-config", str(path), "--out", str(tmp_path / "c.toml")]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and why in err[0], err
    assert not (tmp_path / "c.toml").exists()
