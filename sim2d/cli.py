"""``ivs-sim``: look at and benchmark the simulator.

  ivs-sim snapshot --instrument A --seed 0 --out scene.png
  ivs-sim bench [--json PATH]
  ivs-sim profiles
  ivs-sim sample-profiles lnd_1to2x --n 20 --seed 61000 --out instruments/

Options follow the convention of all four tools (docs/CLI.md). sim2d imports none of our other
packages, so the few lines of that convention it needs are written out here (``_run``,
``_version``) instead of coming from ``deploy.core.conventions``; a test checks that both agree.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import cv2
import numpy as np

from .camera_profile import load_camera_profile, shipped_camera_profiles
from .distribution import DIST_DIR, load_distribution, write_draws
from .profile import load_profile, shipped_profiles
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


def bench(progress: bool = False) -> dict:
    """Physics steps per second and frame render time (``progress``: say each stage on stderr)."""
    w = PegWorld("A", seed=0, render=True)
    n = 20000
    if progress:
        print(f"bench: {n} physics steps, then 300 frames ...", file=sys.stderr, flush=True)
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


PROG = "ivs-sim"


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """As ``deploy.core.conventions.HelpFormatter``: defaults on every optional flag with a value
    but None (whose help says what unset means), floats to six digits."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.required or action.nargs == 0 or action.default is None:
            return action.help
        if isinstance(action.default, float) and action.help and "%(default)" not in action.help:
            return f"{action.help} (default: {action.default:.6g})"
        return super()._get_help_string(action)


def _version() -> str:
    """``"ivs-sim 0.1.0 (git 1a2b3c4)"``, as ``deploy.core.conventions.version_string`` writes it."""
    try:
        version = metadata.version("ivs")
    except metadata.PackageNotFoundError:
        version = "unknown"
    try:
        rev = subprocess.run(
            ["git", "describe", "--always", "--dirty=+dirty", "--abbrev=7"],
            cwd=Path(__file__).resolve().parent, capture_output=True, text=True, timeout=2,
            check=True,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        rev = ""
    return f"{PROG} {version}" + (f" (git {rev})" if rev else "")


class _Stderr(logging.StreamHandler):
    """Logs to the current ``sys.stderr`` (as ``deploy.core.conventions.StderrHandler``)."""

    @property  # type: ignore[override]
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


def _verbosity(p: argparse.ArgumentParser) -> None:
    p.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                   help="more logging: -v debug (and tracebacks on errors)")  # fmt: skip
    p.add_argument("-q", "--quiet", action="count", default=argparse.SUPPRESS,
                   help="less logging: -q warnings only, -qq errors only")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=_Formatter)
    ap.add_argument("--version", action="version", version=_version())
    ap.set_defaults(verbose=0, quiet=0)
    _verbosity(ap)
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    def add(name: str, help: str) -> argparse.ArgumentParser:
        s = sub.add_parser(name, help=help, description=help, formatter_class=_Formatter)
        s.add_argument("--version", action="version", version=_version())
        _verbosity(s)
        s.set_defaults(_parser=s)
        return s

    s = add("snapshot", "write a picture of a scene")
    s.add_argument("--instrument", default="A", help="profile name or TOML path")
    s.add_argument("--seed", type=int, default=0, help="scene seed")
    s.add_argument("--out", type=Path, default=Path("scene.png"), help="PNG to write")
    b = add("bench", "physics and rendering speed")
    b.add_argument("--no-progress", action="store_true", help="say nothing on stderr while it runs")
    b.add_argument(
        "--json", type=Path, default=None, metavar="PATH",
        help="also write the measurements as JSON to PATH ('-' = stdout, instead of the table)",
    )  # fmt: skip
    add("profiles", "list the shipped instrument profiles, distributions and camera profiles")
    d = add("sample-profiles", "draw instruments from a distribution and write them as profiles")
    d.add_argument("distribution", help="shipped distribution name or TOML path (docs/WORLD.md)")
    d.add_argument("--n", type=int, default=20, help="how many instruments to draw")
    d.add_argument("--seed", type=int, default=0, help="draw seed (draw i of seed S is fixed)")
    d.add_argument("--out", type=Path, required=True, help="folder for the profile TOML files")
    return ap


def _dispatch(args: argparse.Namespace) -> None:
    if args.cmd == "snapshot":
        if args.out.is_dir():  # before rendering: cv2 would only say "could not find a writer"
            raise IsADirectoryError(f"--out {args.out}: is a folder, expected a file name")
        print(snapshot(args.instrument, args.seed, args.out))
    elif args.cmd == "bench":
        r = bench(progress=not args.no_progress)
        if args.json is not None and str(args.json) == "-":
            print(json.dumps(r, indent=2, sort_keys=True))
            return
        w = max(len(k) for k in r)
        print("\n".join(f"{k:<{w}}  {v:.4g}" if isinstance(v, float) else f"{k:<{w}}  {v}"
                        for k, v in r.items()))  # fmt: skip
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(r, indent=2, sort_keys=True) + "\n")
            if logging.getLogger().isEnabledFor(logging.INFO):  # -q silences it
                print(f"wrote {args.json}", file=sys.stderr)
    elif args.cmd == "profiles":
        for name in shipped_profiles():
            print(f"{name:6s} {load_profile(name).description}")
        for path in sorted(DIST_DIR.glob("*.toml")):
            print(f"{path.stem:6s} (distribution) {load_distribution(path).description}")
        for name in shipped_camera_profiles():
            print(f"{name:6s} (camera) {load_camera_profile(name).description}")
    elif args.cmd == "sample-profiles":
        if args.n < 1:
            args._parser.error(f"--n must be >= 1, got {args.n}")  # a usage error: exit 2
        if args.out.exists() and not args.out.is_dir():
            raise NotADirectoryError(f"--out {args.out}: is a file, expected a folder")
        dist = load_distribution(args.distribution)
        for path in write_draws(dist, args.seed, args.n, args.out):
            print(path)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ivs-sim`` console script (exit 0 / 1 runtime error / 2 usage)."""
    verbose = 0
    try:
        args = build_parser().parse_args(argv)  # exits 2 on a usage error
        verbose, steps = args.verbose, args.quiet - args.verbose
        logging.basicConfig(
            level=min(max(logging.INFO + 10 * steps, logging.DEBUG), logging.CRITICAL),
            format="%(levelname)s %(name)s: %(message)s", handlers=[_Stderr()], force=True,
        )  # fmt: skip
        _dispatch(args)
        sys.stdout.flush()
    except BrokenPipeError:  # `| head` closed the pipe: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # a runtime error: one line, the traceback only with -v
        if verbose:
            logging.getLogger(PROG).exception("traceback")
        print(f"{PROG}: error: {' '.join(str(e).split()) or type(e).__name__}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
