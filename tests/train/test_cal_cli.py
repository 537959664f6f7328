"""The CAL baseline through the three real entry points, at a tiny budget: record calibration
motion, fit the tip model, evaluate it."""

from __future__ import annotations

import json
from pathlib import Path

import collect.cli
import deploy.cli
import train.cli


def test_fiducial_calibrate_eval(tmp_path: Path, capsys) -> None:
    npz, model, js = tmp_path / "cal.npz", tmp_path / "cal.onnx", tmp_path / "e.json"
    assert collect.cli.main(["fiducial", "-q", "--samples", "60", "--out", str(npz),
                             "--no-progress"]) == 0  # fmt: skip
    assert train.cli.main(["calibrate", "-q", "--data", str(npz), "--out", str(model),
                           "--steps", "20", "--members", "1", "--no-progress",
                           "--json", "-"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    rep = json.loads(out[out.index("{") :])
    assert rep["samples"] == 60 and rep["val_error_after_mm"] > 0
    # the fitted tip model explains part of the cable error it was fitted to, on held-out samples
    assert rep["val_error_after_mm"] < 0.8 * rep["val_error_before_mm"], rep
    assert deploy.cli.main(["eval", "-q", "--policy", "cal", "--calibration", str(model),
                            "--trials", "1", "--workers", "1", "--no-progress",
                            "--json", str(js)]) == 0  # fmt: skip
    s = json.loads(js.read_text())
    assert s["provenance"]["calibration"]["digest"].startswith("sha256:")
    assert s["transfers_attempted"] >= 6 and len(s["trial_rows"]) == 1
