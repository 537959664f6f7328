"""``ivs-deploy eval`` rows, ``replay`` and the plots, through the real entry point."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pictures import picture

from deploy.cli import main
from deploy.trials.stats import format_rate, wilson_interval

SEED = 60000


def test_wilson_interval_known_values() -> None:
    lo, hi = wilson_interval(116, 119)
    assert (round(100 * lo, 1), round(100 * hi, 1)) == (92.8, 99.1)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    assert wilson_interval(10, 10)[1] == 1.0 and wilson_interval(0, 10)[0] == 0.0
    assert format_rate(116, 119).startswith("97.5 % (116/119, 95 % CI 92.8-99.1)")
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(5, 3)


def test_eval_json_has_provenance_rows_and_plot(tmp_path: Path, assets_dir: Path, capsys) -> None:
    model = assets_dir / "regress_A_k4.onnx"
    js, png = tmp_path / "e.json", tmp_path / "e.png"
    args = ["eval", "-q", "--policy", "ivs", "--model", str(model), "--instrument", "B",
            "--trials", "1", "--seed", str(SEED), "--workers", "1", "--no-progress",
            "--perception", "truth"]  # fmt: skip
    assert main([*args, "--json", str(js), "--plot", str(png)]) == 0
    table = capsys.readouterr().out
    assert "95 % CI" in table and "seeds with a failure" in table
    s = json.loads(js.read_text())
    prov = s["provenance"]
    assert prov["model"]["digest"].startswith("sha256:") and prov["model"]["k"] == 4
    assert {"omega", "kappa"} <= set(prov["model"]) and prov["profile"]["name"] == "B"
    assert prov["profile"]["digest"].startswith("sha256:") and prov["seeds"] == [SEED, SEED]
    assert prov["perception"]["mode"] == "sim-rgbd" and prov["code_version"].startswith("ivs ")
    (row,) = s["trial_rows"]
    assert row["seed"] == SEED and row["transfers_attempted"] == s["transfers_attempted"]
    assert s["failed_seeds"] == ([SEED] if row["failures"] else [])
    assert s["intervals"]["transfer"]["ci95_low"] <= s["transfer_success_rate"]
    picture(png)

    # replay re-runs exactly that trial and renders it
    frame, video = tmp_path / "f.png", tmp_path / "t.png"
    replay = ["replay", "-q", "--policy", "ivs", "--model", str(model), "--instrument", "B",
              "--seed", str(SEED), "--out", str(video), "--frame", str(frame), "--period", "2",
              "--width", "96", "--json", "-", "--perception", "truth"]  # fmt: skip
    assert main(replay) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["row"] == row and r["frames"] > 10
    picture(frame)
    assert video.exists()

    # several cells side by side
    out = tmp_path / "cells.png"
    assert main(["plot", str(js), str(js), "--out", str(out)]) == 0
    two, one = picture(out), picture(png)
    assert two.shape != one.shape or (two != one).any()  # two cells are drawn, not one


def test_replay_refuses_an_unknown_video_type(tmp_path: Path, capsys) -> None:
    assert main(["replay", "-q", "--seed", "1", "--out", str(tmp_path / "x.avi")]) == 1
    assert "must end in .mp4, .gif or .png" in capsys.readouterr().err
