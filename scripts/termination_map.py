"""Where a model votes "done" on a pick: its termination vote over tool positions about the grasp point.

    python scripts/termination_map.py --model data/ivs_A_k4.onnx [--scenes 12] [--seed 30000]
        [--out out/termination_map]

For each scene (a block on a random peg with three neighbours, the ideal instrument so that the
tool is where it is put), the tool is set down at rest at every point of a 1 mm grid around the
grasp point the coarse plan picks (the wall whose jaw roll is nearest 0), at the planned roll,
jaws open, and the ensemble is asked on the servo's crop. A cell *terminates* when the model's
exported rule (kappa of its members at omega) votes; it is a *false stop* when it terminates
where closing the jaws would miss (``sim2d.geometry.pick_ok``). A false stop that a coarse
approach can reach is a pick that fails with the vote: the map shows where.

Writes ``termination_map.json`` (counts and every false-stop cell) and ``termination_map.png``
(share of scenes that vote per cell, the grasp region outlined, the false stops marked). The
scene seeds here are development seeds by default; pass others to report.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from deploy.policy.coarse import CoarseConfig, plan_pick
from deploy.policy.onnx_policy import OnnxEnsemble
from deploy.policy.servo import preprocess_from_policy
from deploy.trials.plots import _save, pyplot
from sim2d import PegWorld, Pose
from sim2d import geometry as g

SETTLE_S = 0.25  # rest after each set-down, so the frame is of a still tool


def scene_map(
    policy: OnnxEnsemble, preprocess, seed: int, grid: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(votes, terminates, would-grasp) over ``grid`` x ``grid`` offsets (normal, along) for one
    scene."""
    w = PegWorld("ideal", seed=seed, render=True)
    rng = np.random.default_rng([seed, 3])
    peg = int(rng.integers(len(g.PEGS_MM)))
    group = g.LEFT_PEGS if peg in g.LEFT_PEGS else g.RIGHT_PEGS
    others = rng.choice([q for q in group if q != peg], size=3, replace=False).tolist()
    pegs = sorted([peg, *others])
    w.reset(seed=seed, blocks={q: float(rng.uniform(0, 2 * math.pi / 3)) for q in pegs})
    b = w.judge.block(pegs.index(peg))
    plan = plan_pick(b.block_id, b.x, b.y, b.yaw, CoarseConfig().preferred_roll)  # deploy's plan
    n = plan.offset_xy / np.linalg.norm(plan.offset_xy)  # the grasped wall's outward normal
    t = np.array([-n[1], n[0]])
    center = w.camera.world_to_pixel(np.asarray(g.PEGS_MM[peg], dtype=float))
    votes = np.zeros((len(grid), len(grid)))
    term = np.zeros_like(votes, dtype=bool)
    grasp = np.zeros_like(term)
    for i, dn in enumerate(grid):
        for j, dt in enumerate(grid):
            p = plan.grasp_xy + dn * n + dt * t
            w.stage.teleport_tool(Pose(float(p[0]), float(p[1]), plan.roll))
            w.clock.sleep_until(w.t + SETTLE_S)
            out = policy.query(preprocess(w.camera.read().rgb, center), "pick")
            votes[i, j], term[i, j] = out.votes, out.terminate
            tip = w.judge.tip_pose().xy()
            grasp[i, j] = g.pick_ok(tip, plan.roll, np.array([b.x, b.y]), b.yaw) is not None
    return votes, term, grasp


def plot(share: np.ndarray, grasp: np.ndarray, false_share: np.ndarray, grid, title, path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.6, 4.8))
    ext = (grid[0] - 0.5, grid[-1] + 0.5, grid[0] - 0.5, grid[-1] + 0.5)
    im = ax.imshow(share, origin="lower", extent=ext, cmap="Greens", vmin=0, vmax=1)
    ax.contour(grid, grid, grasp.astype(float), levels=[0.5], colors="k", linewidths=1)
    fi, fj = np.nonzero(false_share > 0)
    ax.scatter(grid[fj], grid[fi], s=40 * false_share[fi, fj] + 8, c="red", marker="x",
               label="false stop (jaws would miss)")  # fmt: skip
    ax.set_xlabel("along the wall (mm)")
    ax.set_ylabel("along the wall's outward normal (mm)")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="upper right", fontsize=7)
    fig.colorbar(im, ax=ax, label="share of scenes that vote done")
    _save(plt, fig, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="exported IVS ensemble (ONNX)")
    ap.add_argument("--scenes", type=int, default=12, help="scenes (one seed each)")
    ap.add_argument("--seed", type=int, default=30000, help="first scene seed")
    ap.add_argument("--reach", type=float, default=16.0, help="grid half-width (mm)")
    ap.add_argument("--out", type=Path, default=Path("out/termination_map"), help="output folder")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    a = ap.parse_args()
    if a.scenes < 1 or not a.reach > 0:
        ap.error("--scenes must be >= 1 and --reach > 0")
    policy = OnnxEnsemble(a.model)
    pre = preprocess_from_policy(policy)
    grid = np.arange(-a.reach, a.reach + 1e-9, 1.0)
    maps = [
        scene_map(policy, pre, a.seed + k, grid)
        for k in tqdm(range(a.scenes), desc="scenes", unit="scene", disable=a.no_progress)
    ]
    votes, term, grasp = (np.stack(m) for m in zip(*maps, strict=True))
    false = term & ~grasp
    cells = [
        {"scene": a.seed + int(s), "normal_mm": float(grid[i]), "along_mm": float(grid[j]),
         "votes": int(votes[s, i, j])}
        for s, i, j in np.argwhere(false)
    ]  # fmt: skip
    summary = {
        "model": str(a.model),
        "rule": {"omega": policy.omega, "kappa": policy.kappa, "members": policy.members},
        "scenes": a.scenes,
        "first_seed": a.seed,
        "grid_mm": [float(grid[0]), float(grid[-1]), 1.0],
        "cells": int(term.size),
        "terminate": int(term.sum()),
        "terminate_where_grasp": int((term & grasp).sum()),
        "grasp_cells": int(grasp.sum()),
        "false_stops": int(false.sum()),
        "scenes_with_false_stops": int(false.any(axis=(1, 2)).sum()),
        "false_stop_cells": cells,
    }
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "termination_map.json").write_text(json.dumps(summary, indent=1) + "\n")
    title = (
        f"{Path(a.model).name}: {summary['false_stops']} false stops in "
        f"{summary['scenes_with_false_stops']} of {a.scenes} scenes (seeds {a.seed}+)"
    )
    plot(term.mean(axis=0), grasp.mean(axis=0) >= 0.5, false.mean(axis=0), grid, title,
         a.out / "termination_map.png")  # fmt: skip
    print(
        f"{summary['terminate']} of {summary['cells']} cells vote done, "
        f"{summary['terminate_where_grasp']} where the jaws would grasp; "
        f"{summary['false_stops']} false stops in {summary['scenes_with_false_stops']} scenes "
        f"-> {a.out / 'termination_map.png'}"
    )


if __name__ == "__main__":
    main()
