"""Localisation bench: ``deploy.vision.perception`` against the simulator's judge.

Random trial-like scenes (3-6 blocks on random pegs, sometimes one block in the jaws in transit
above the board or one dropped beside a peg by a failed place, the tool often hovering over the
scene), rendered as RGB-D frames through a
camera profile's *true* mapping; the perception gets only the *nominal* one. For every profile
it reports block centre and yaw error (mean, p95; yaw modulo 120 deg), peg error, blocks put on
the wrong peg, seated blocks missed (hidden or not found), refused frames and the time per frame
on one core. ``drawn`` stands for a fresh random mount per scene (``sim2d.sample_camera_profile``).

Reporting seeds start at 60000; tune only on seeds below 50000 (docs/PERCEPTION.md).

    nice -n 15 .venv/bin/python scripts/bench_perception.py --scenes 60 --json out.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import cv2
import numpy as np

from deploy.vision.perception import PerceptionError, perceive_frame
from sim2d import PEGS_MM, PegWorld, Pose, sample_camera_profile
from sim2d import geometry as g

TARGETS = {  # the numbers this localisation is built to meet
    "centre_mean_mm": 0.3,
    "centre_p95_mm": 0.6,
    "yaw_mean_deg": 1.5,
    "yaw_p95_deg": 3.0,
    "peg_mean_mm": 0.2,
    "wrong_peg": 0,
    "ms_per_frame": 50.0,
}


def make_scene(world: PegWorld, seed: int) -> dict:
    """Set up one random scene in ``world``; returns what was set up."""
    r = np.random.default_rng([seed, 0x5CE])
    n = int(r.integers(3, 7))
    pegs = [int(p) for p in r.choice(g.N_PEGS, n, replace=False)]
    world.reset(seed, blocks=g.random_block_yaws(r, pegs))
    kinds = ["transit", "dropped", "hover", "hover_block", "away"]
    kind = str(r.choice(kinds, p=[0.25, 0.15, 0.25, 0.2, 0.15]))
    lift = float(r.uniform(0.0, 0.6))  # height actuator: 0 up .. 0.6 (a held block above pegs)
    if kind == "dropped":  # a failed place: dropped 3.5-9 mm beside a free peg
        b = world.judge.blocks()[int(r.integers(n))]
        world.stage.teleport_tool(Pose(b.x, b.y, float(r.uniform(-1.5, 1.5))), down=True)
        world.stage.put_in_jaws(b.block_id, (0.0, 0.0), int(r.integers(3)))
        free = [p for p in range(g.N_PEGS) if p not in pegs]
        peg = g.PEGS_MM[free[int(r.integers(len(free)))]]
        a = r.uniform(0, 2 * math.pi)
        at = peg + r.uniform(3.5, 9.0) * np.array([math.cos(a), math.sin(a)])
        tip = world.judge.tip_pose()
        held = world.judge.block(b.block_id)
        to = at - np.array([held.x - tip.x, held.y - tip.y])
        world.stage.teleport_tool(Pose(float(to[0]), float(to[1]), tip.roll), True, False)
        world.robot.set_jaw(True)
        world.stage.teleport_tool(Pose(float(r.uniform(5, 96)), float(r.uniform(5, 58)), 0.0))
    elif kind == "transit":
        b = world.judge.blocks()[int(r.integers(n))]
        world.stage.teleport_tool(Pose(b.x, b.y, float(r.uniform(-1.5, 1.5))), down=True)
        world.stage.put_in_jaws(b.block_id, tuple(r.uniform(-0.5, 0.5, 2)), int(r.integers(3)))
        target = Pose(float(r.uniform(5, 96)), float(r.uniform(5, 58)), world.judge.tip_pose().roll)
        world.stage.teleport_tool(target, down=False, jaw_open=False)
    elif kind in ("hover", "hover_block"):
        if kind == "hover_block":
            b = world.judge.blocks()[int(r.integers(n))]
            xy = np.array([b.x, b.y]) + r.uniform(-6, 6, 2)
        else:
            xy = r.uniform((5, 5), (96, 58))
        world.stage.teleport_tool(Pose(float(xy[0]), float(xy[1]), float(r.uniform(-1.5, 1.5))))
    if kind != "away":
        world.height.value = world.height.target = lift  # hovering between travel and grasp
    return {"kind": kind, "blocks": n}


def yaw_error_deg(a: float, b: float) -> float:
    d = (a - b) % (2 * math.pi / 3)
    return math.degrees(min(d, 2 * math.pi / 3 - d))


def bench_profile(name: str, seeds: range) -> dict:
    centre, yaw, peg_err, times = [], [], [], []
    wrong, missed_hidden, missed, refused, seated = 0, 0, 0, [], 0
    missed_at: list[str] = []
    world = None
    for seed in seeds:
        cam = sample_camera_profile(seed) if name == "drawn" else name
        if world is None or name == "drawn":
            world = PegWorld("ideal", seed=seed, camera=cam, depth=True)
        make_scene(world, seed)
        rgb, height = world.render(), world.render_height()
        t0 = time.perf_counter()
        try:
            obs = perceive_frame(rgb, height, world.camera.affine)
        except PerceptionError as e:
            refused.append(f"{seed}: {e}")
            continue
        finally:
            times.append(time.perf_counter() - t0)
        truth = {b.peg_id: b for b in world.judge.blocks() if b.state == "on_peg"}
        seated += len(truth)
        peg_err.extend(np.linalg.norm(obs.pegs - PEGS_MM, axis=1)[list(obs.fit.pegs_seen)])
        found = set()
        for b in obs.blocks:
            t = truth.get(b.peg_id)
            if t is None:
                wrong += 1
                continue
            found.add(b.peg_id)
            centre.append(math.hypot(b.x - t.x, b.y - t.y))
            yaw.append(yaw_error_deg(b.yaw, t.yaw))
        for p in set(truth) - found:
            if p in obs.occluded_pegs:
                missed_hidden += 1
            else:
                missed += 1
                missed_at.append(f"{seed}: peg {p}")

    def stat(v, q=None):
        if not v:
            return float("nan")
        return float(np.percentile(v, q)) if q else float(np.mean(v))

    return {
        "profile": name,
        "scenes": len(seeds),
        "blocks_seated": seated,
        "blocks_measured": len(centre),
        "centre_mean_mm": stat(centre),
        "centre_p95_mm": stat(centre, 95),
        "centre_max_mm": float(max(centre)) if centre else float("nan"),
        "yaw_mean_deg": stat(yaw),
        "yaw_p95_deg": stat(yaw, 95),
        "peg_mean_mm": stat(peg_err),
        "wrong_peg": wrong,
        "missed_occluded": missed_hidden,
        "missed": missed,
        "refused": len(refused),
        "refusals": refused[:10],
        "missed_at": missed_at[:10],
        "ms_per_frame": 1000 * stat(times),
        "ms_median": 1000 * stat(times, 50),
        "ms_p95": 1000 * stat(times, 95),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=60, help="scenes per profile (default 60)")
    ap.add_argument("--seed", type=int, default=60000, help="first scene seed (default 60000)")
    ap.add_argument(
        "--profiles",
        nargs="+",
        default=["mount_left", "mount_right", "noisy_depth", "drawn"],
        help="camera profiles (names, paths, or 'drawn'); default: the three shipped "
        "development mounts and a random mount per scene",
    )
    ap.add_argument("--json", help="write the result as JSON to this path ('-' = stdout)")
    a = ap.parse_args(argv)
    cv2.setNumThreads(1)
    rows = []
    for k, name in enumerate(a.profiles):
        start = a.seed + k * a.scenes
        rows.append(bench_profile(name, range(start, start + a.scenes)))
    allc = {k: sum(r[k] for r in rows) for k in ("wrong_peg", "refused", "missed", "scenes")}
    result = {"seed": a.seed, "profiles": rows, "totals": allc, "targets": TARGETS}
    if a.json == "-":
        json.dump(result, sys.stdout, indent=2)
        return 0
    cols = [
        ("profile", "{:>12}"),
        ("scenes", "{:>6}"),
        ("centre_mean_mm", "{:>8.3f}"),
        ("centre_p95_mm", "{:>8.3f}"),
        ("yaw_mean_deg", "{:>8.2f}"),
        ("yaw_p95_deg", "{:>8.2f}"),
        ("peg_mean_mm", "{:>8.3f}"),
        ("wrong_peg", "{:>6}"),
        ("missed_occluded", "{:>6}"),
        ("missed", "{:>6}"),
        ("refused", "{:>6}"),
        ("ms_per_frame", "{:>6.1f}"),
        ("ms_median", "{:>6.1f}"),
    ]
    print(" ".join(f"{c[:8]:>8}" for c, _ in cols))
    for r in rows:
        print(" ".join(f.format(r[c]) for c, f in cols))
    print(f"totals: {allc}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
