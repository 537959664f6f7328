"""Registration on the simulator, measured against the truth the robot never sees.

For each camera profile and instrument: run ``deploy.rig.register.register`` (the ball on the
shaft against the encoder pose) and report, as RMS over a 2 mm grid on the board, in pixels:

- ``board_px``: the layout's board->pixel map vs the camera's true one (``Judge.camera_affine``);
- ``robot_px``: the fitted robot->pixel map vs the true one, for the ball: the camera's true
  map of (the instrument's noise-free static cable map of the encoder pose, at the run's roll,
  plus the ball's offset);
- ``ball_vs_camera_px``: the same fit against the true ball position vs the camera's true map;
- ``vs_camera_px``: the fitted robot->pixel map vs the camera's true board map: what the cable
  error adds when the robot frame is taken for the board frame;
- ``fit rms`` (encoder) and ``det rms`` (the same fit against the true ball position): the second
  is detection noise alone, the difference the cable's per-move error and dead band.

  nice -n 19 .venv/bin/python scripts/bench_registration.py --seeds 3
"""

from __future__ import annotations

import argparse
import json

import numpy as np

import sim2d
from deploy.rig.register import RegistrationConfig, register
from deploy.vision.registration_fit import apply_affine, fit_affine_2d


def board_grid() -> np.ndarray:
    xs, ys = np.meshgrid(np.arange(0, 101.5, 2.0), np.arange(0, 63.1, 2.0))
    return np.column_stack([xs.ravel(), ys.ravel()])


def measure(instrument: str, camera: str, seed: int, nx: int = 5, ny: int = 4) -> dict:
    cfg = RegistrationConfig(instrument=instrument, camera=camera, seed=seed, nx=nx, ny=ny)
    reg = register(cfg)
    world = sim2d.PegWorld(instrument, seed=seed, camera=camera, render=False)
    true_cam = world.judge.camera_affine()
    b = board_grid()
    off = np.asarray(cfg.marker_offset_mm)
    inst = world.instrument
    tip = np.array([inst.static_map(np.array([x, y, cfg.roll]), np.zeros(2)) for x, y in b])
    true_robot_px = apply_affine(true_cam, tip + off)
    d = reg.detail

    def rms(a, c):
        return float(np.sqrt(np.mean(np.sum((a - c) ** 2, axis=1))))

    keep = np.isfinite(d["pixel"]).all(axis=2).all(axis=1)
    true_ball = np.nanmean(d["true_tip"], axis=1)[keep] + off
    det = fit_affine_2d(true_ball, np.nanmean(d["pixel"], axis=1)[keep])
    return {
        "instrument": instrument,
        "camera": camera,
        "seed": seed,
        "points": reg.points,
        "fit_rms_px": reg.rms_px,
        "fit_rms_mm": reg.rms_mm,
        "det_rms_px": det.rms,
        "board_px": rms(apply_affine(reg.board_to_px, b), apply_affine(true_cam, b)),
        "robot_px": rms(apply_affine(reg.robot_to_px, b + off), true_robot_px),
        "ball_vs_camera_px": rms(det.apply(b), apply_affine(true_cam, b)),
        "vs_camera_px": rms(apply_affine(reg.robot_to_px, b), apply_affine(true_cam, b)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="episodes per case (default: 3)")
    ap.add_argument("--seed", type=int, default=60000, help="first seed (default: 60000)")
    ap.add_argument("--instruments", default="ideal,A,B,C", help="(default: ideal,A,B,C)")
    ap.add_argument(
        "--cameras", default="mount_left,mount_right,noisy_depth", help="(default: the 3 mounts)"
    )
    ap.add_argument("--nx", type=int, default=5, help="grid columns (default: 5)")
    ap.add_argument("--ny", type=int, default=4, help="grid rows (default: 4)")
    ap.add_argument("--json", default=None, help="write the rows here (default: none)")
    a = ap.parse_args()
    rows = [
        measure(i, c, s, a.nx, a.ny)
        for i in a.instruments.split(",")
        for c in a.cameras.split(",")
        for s in range(a.seed, a.seed + a.seeds)
    ]
    keys = ["fit_rms_px", "det_rms_px", "board_px", "robot_px", "ball_vs_camera_px", "vs_camera_px"]
    print("instrument camera       " + " ".join(f"{k:>17}" for k in keys) + "  (mean / max)")
    for i in a.instruments.split(","):
        for c in a.cameras.split(","):
            sel = [r for r in rows if r["instrument"] == i and r["camera"] == c]
            cells = [
                f"{np.mean([r[k] for r in sel]):8.3f}/{np.max([r[k] for r in sel]):<8.3f}"
                for k in keys
            ]
            print(f"{i:<10} {c:<13} " + " ".join(f"{x:>17}" for x in cells))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
