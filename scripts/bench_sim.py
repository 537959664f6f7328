"""Simulator benchmark: physics steps/s, frame render time, sim/wall ratio of a whole UNCAL trial
on one core with rendering on (a frame rendered every camera period). Prints JSON."""

from __future__ import annotations

import argparse
import json
import time

from deploy.policy.coarse import CoarsePolicy
from deploy.rig.sim import SimSession
from deploy.trials.trial import run_trial
from sim2d.cli import bench


class RenderingClock:
    """Steps the world in camera periods and renders a frame each period."""

    def __init__(self, session: SimSession, fps: float) -> None:
        self.s, self.period, self.frames = session, 1.0 / fps, 0
        self.next_frame = session.clock.now()

    def now(self) -> float:
        return self.s.clock.now()

    def sleep_until(self, t: float) -> None:
        while self.next_frame <= t:
            self.s.clock.sleep_until(self.next_frame)
            self.s.world.render()
            self.frames += 1
            self.next_frame += self.period
        self.s.clock.sleep_until(t)


def trial_ratio(fps: float | None, seed: int = 0) -> dict:
    s = SimSession.make("A", seed, render=fps is not None)
    clock = RenderingClock(s, fps) if fps else s.clock
    coarse = CoarsePolicy(s.robot, clock)
    t0 = time.perf_counter()
    tr = run_trial(coarse, clock, s.perceive, s.referee, seed)
    wall = time.perf_counter() - t0
    return {
        "fps": fps,
        "sim_s": tr.sim_time_s,
        "wall_s": wall,
        "ratio": tr.sim_time_s / wall,
        "frames": getattr(clock, "frames", 0),
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument(
        "--json", default=None, metavar="PATH",
        help="also write the measurements as JSON to PATH ('-' = stdout, instead of the table)",
    )  # fmt: skip
    args = ap.parse_args()
    out = bench()
    out["trial_no_render"] = trial_ratio(None)
    out["trial_render_10fps"] = trial_ratio(10.0)
    out["trial_render_30fps"] = trial_ratio(30.0)
    if args.json == "-":
        print(json.dumps(out, indent=2))
        return
    print(table(out))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


def table(out: dict) -> str:
    """The measurements as two columns; the trials as "sim s / wall s = ratio"."""
    rows = [(k, v) for k, v in out.items() if not k.startswith("trial_")]
    for k, t in out.items():
        if k.startswith("trial_"):
            rows.append((k, f"{t['sim_s']:.1f} s simulated / {t['wall_s']:.2f} s wall = "
                             f"{t['ratio']:.0f}x real time, {t['frames']} frames"))  # fmt: skip
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v:.4g}" if isinstance(v, float) else f"{k:<{w}}  {v}"
                     for k, v in rows)  # fmt: skip


if __name__ == "__main__":
    main()
