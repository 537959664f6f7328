"""``ivs-sim``: look at and benchmark the simulator.

ivs-sim snapshot --instrument A --seed 0 --out scene.png
ivs-sim bench [--json OUT]
ivs-sim profiles
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from .profile import ProfileError, load_profile, shipped_profiles
from .world import PegWorld, Pose


def snapshot(instrument: str, seed: int, out: Path) -> Path:
    """Render the start of a trial with the tool hovering over the first block."""
    w = PegWorld(instrument, seed=seed)
    b = w.perceive().blocks[0]
    w.robot.move_to(Pose(b.x + 5.0, b.y, 0.0))
    w.clock.sleep(4.0)
    img = w.camera.read().rgb
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {out}")
    return out


def bench(seconds: float = 20.0) -> dict:
    """Physics steps per second, frame render time, and sim/wall ratio of a scripted trial."""
    w = PegWorld("A", seed=0, render=True)
    n = 20000
    t0 = time.perf_counter()
    for _ in range(n):
        w.step()
    steps_per_s = n / (time.perf_counter() - t0)
    times = []
    for _i in range(300):
        w.step_to(w.t + 1 / 30)
        t1 = time.perf_counter()
        w.render()
        times.append(time.perf_counter() - t1)
    times_ms = np.array(times) * 1e3
    return {
        "physics_hz": 500,
        "physics_steps_per_s": steps_per_s,
        "render_ms_p50": float(np.percentile(times_ms, 50)),
        "render_ms_p99": float(np.percentile(times_ms, 99)),
        "frame_shape": list(w.render().shape),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="ivs-sim", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("snapshot", help="write a picture of a scene")
    s.add_argument("--instrument", default="A", help="profile name or TOML path")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", type=Path, default=Path("scene.png"))
    b = sub.add_parser("bench", help="physics and rendering speed")
    b.add_argument("--json", type=Path, default=None)
    sub.add_parser("profiles", help="list the shipped instrument profiles")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "snapshot":
            print(snapshot(args.instrument, args.seed, args.out))
        elif args.cmd == "bench":
            r = bench()
            print(json.dumps(r, indent=2))
            if args.json:
                args.json.write_text(json.dumps(r, indent=2))
        elif args.cmd == "profiles":
            for name in shipped_profiles():
                p = load_profile(name)
                print(f"{name:6s} {p.description}")
    except ProfileError as e:
        print(f"ivs-sim: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
