"""``ivs-collect``: inspect, verify and record demo stores.

Subcommands::

    ivs-collect info STORE [--json]       episodes per subtask and peg, frames, size on disk
    ivs-collect verify STORE [--quick]    check every invariant; exit 1 naming the problem
    ivs-collect bench [--source sim]      compression and write speed on full-size frames
    ivs-collect sim --out STORE ...       the whole protocol with the scripted supervisor
    ivs-collect teleop --backend sim|dvrk --out STORE ...   interactive recording
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from collect.lock import read_holder
from collect.operators import TerminalError
from collect.schema import SUBTASKS, StoreError
from collect.store import DemoReader, check_store, store_size_bytes

log = logging.getLogger(__name__)


def store_summary(path: str | Path) -> dict[str, Any]:
    """What `info` reports, as a JSON-able dict. Raises StoreError on a damaged store."""
    r = DemoReader(path)
    counts = r.counts(accepted_only=False)
    pegs = sorted({p for _, p in counts})
    ends = r.episode_ends
    lengths = ends - [0, *ends[:-1]] if len(ends) else ends
    frames_by: dict[str, int] = dict.fromkeys(SUBTASKS, 0)
    for s, n in zip(r.meta.get("subtask", []), lengths.tolist(), strict=True):
        frames_by[s] = frames_by.get(s, 0) + n
    holder = read_holder(Path(path))
    return {
        "path": str(path),
        "layout": r.attrs.get("layout"),
        "version": r.attrs.get("version"),
        "fps": r.attrs.get("fps"),
        "episodes": len(r),
        "accepted": int(sum(r.meta.get("accepted", []))),
        "frames": r.num_frames,
        "frames_per_subtask": frames_by,
        "episodes_per_subtask": {
            s: sum(n for (t, _), n in counts.items() if t == s) for s in SUBTASKS
        },
        "episodes_per_peg": {str(p): {s: counts.get((s, p), 0) for s in SUBTASKS} for p in pegs},
        "instruments": sorted(set(r.meta.get("instrument", []))),
        "operators": sorted(set(r.meta.get("operator", []))),
        "size_bytes": store_size_bytes(path),
        "arrays": r.array_info(),
        "camera": r.attrs.get("camera"),
        "producer": r.attrs.get("producer"),
        "fingerprint": r.fingerprint(),
        "writer": holder if holder and holder.get("held") else None,
        "problems": check_store(path, deep=False).errors,  # chunk headers, meta rows
    }


def format_summary(s: dict[str, Any]) -> str:
    """`store_summary` as text."""
    lines = [
        f"{s['path']}: {s['layout']} v{s['version']}, {s['fps']} fps",
        f"episodes {s['episodes']} ({s['accepted']} accepted), frames {s['frames']},"
        f" {s['size_bytes'] / 1e6:.1f} MB on disk",
    ]
    for sub in SUBTASKS:
        lines.append(
            f"  {sub:5}: {s['episodes_per_subtask'][sub]:4d} episodes,"
            f" {s['frames_per_subtask'].get(sub, 0):6d} frames"
        )
    if s["episodes_per_peg"]:
        lines.append("  peg   " + "".join(f"{p:>4}" for p in s["episodes_per_peg"]))
        for sub in SUBTASKS:
            lines.append(
                f"  {sub:5} " + "".join(f"{v[sub]:4d}" for v in s["episodes_per_peg"].values())
            )
    lines.append(f"instruments {s['instruments']}, operators {s['operators']}")
    for key, a in s["arrays"].items():
        comp = a["compressor"] or {}
        lines.append(
            f"  data/{key:16} {a['dtype']:8} row {a['row_shape']} chunks {a['chunks']}"
            f" {comp.get('id', '')} {comp.get('cname', '')} L{comp.get('clevel', '')}"
        )
    lines.append(f"fingerprint {s['fingerprint']}")
    for problem in s["problems"]:
        lines.append(f"problem: {problem} (see ivs-collect verify)")
    if s["writer"]:
        lines.append(
            f"open for writing by pid {s['writer'].get('pid')} on {s['writer'].get('host')}"
        )
    return "\n".join(lines)


def cmd_info(a: argparse.Namespace) -> int:
    s = store_summary(a.store)
    print(json.dumps(s, indent=2) if a.json else format_summary(s))
    return 0


def cmd_verify(a: argparse.Namespace) -> int:
    report = check_store(a.store, deep=not a.quick)
    for w in report.warnings:
        print(f"warning: {w}")
    for e in report.errors:
        print(f"error: {e}", file=sys.stderr)
    if report.ok:
        kind = "metadata" if a.quick else "metadata and data digests"
        print(
            f"ok: {report.path}: {report.num_episodes} episodes, {report.num_frames} frames"
            f" ({kind} checked)"
        )
        return 0
    print(f"FAILED: {report.path}: {len(report.errors)} problem(s)", file=sys.stderr)
    return 1


def cmd_bench(a: argparse.Namespace) -> int:
    from collect.bench import format_bench, run_bench

    result = run_bench(a.source, a.frames, a.episodes, a.frames_per_episode, a.seed)
    print(json.dumps(result, indent=2) if a.json else format_bench(result))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ivs-collect", description="Record and inspect IVS demos.")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv debug)")
    sub = p.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("info", help="summarise a demo store")
    s.add_argument("store")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.set_defaults(func=cmd_info)

    s = sub.add_parser("verify", help="check every invariant of a demo store")
    s.add_argument("store")
    s.add_argument("--quick", action="store_true", help="metadata only; skip decoding the data")
    s.set_defaults(func=cmd_verify)

    s = sub.add_parser("bench", help="measure compression and write speed")
    s.add_argument("--source", choices=("synthetic", "sim"), default="synthetic")
    s.add_argument("--frames", type=int, default=24, help="distinct frames to generate")
    s.add_argument("--episodes", type=int, default=10)
    s.add_argument("--frames-per-episode", type=int, default=12)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_bench)

    for add in _RECORDING_PARSERS:
        add(sub)
    return p


def _protocol_args(s: argparse.ArgumentParser) -> None:
    s.add_argument("--out", required=True, help="demo store to create or resume")
    s.add_argument("--instrument", default="A", help="profile name (A, B, C) or TOML path")
    s.add_argument("--reps", type=int, default=15, help="demonstrations per peg and subtask")
    s.add_argument("--seed", type=int, default=0, help="base seed of the scenes")
    s.add_argument("--pegs", default="0-11", help="target pegs, e.g. 0-11 or 0,3,7")
    s.add_argument("--subtasks", default="pick,place")


def _pegs(text: str) -> tuple[int, ...]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += range(int(lo), int(hi or lo) + 1)
    return tuple(out)


def _protocol(a: argparse.Namespace) -> Any:
    from collect.protocol import ProtocolConfig

    return ProtocolConfig(
        reps=a.reps, seed=a.seed, pegs=_pegs(a.pegs), subtasks=tuple(a.subtasks.split(","))
    )


def cmd_sim(a: argparse.Namespace) -> int:
    from collect.record import SimRecordConfig, record_sim

    cfg = SimRecordConfig(
        out=Path(a.out), instrument=a.instrument, protocol=_protocol(a), durable=a.durable,
        progress=not a.no_progress,
    )  # fmt: skip
    summary = record_sim(cfg)
    if a.json:
        print(json.dumps(summary, indent=2))
    else:
        print(summary.pop("progress"))
        print(json.dumps(summary, indent=2))
    return 0 if summary["session"]["complete"] else 1


def cmd_teleop(a: argparse.Namespace) -> int:
    from collect.record import TeleopConfig, record_teleop

    dvrk = None
    if a.backend == "dvrk":
        import dataclasses

        from collect.dvrk_backend import DvrkRecorderConfig, _default_dvrk

        dvrk = DvrkRecorderConfig(
            instrument=a.instrument, dvrk=dataclasses.replace(_default_dvrk(), arm=a.arm)
        )
    cfg = TeleopConfig(
        out=Path(a.out), backend=a.backend, instrument=a.instrument, protocol=_protocol(a),
        user=a.user, step_mm=a.step, view_png=Path(a.view) if a.view else None, dvrk=dvrk,
        camera=a.camera, camera_config=Path(a.camera_config) if a.camera_config else None,
    )  # fmt: skip
    try:
        summary = record_teleop(cfg)
    except RuntimeError as e:  # the dVRK or camera would not connect: say so, no traceback
        if type(e).__name__ in ("DvrkError", "CameraError"):
            print(f"error: {e}", file=sys.stderr)
            return 1
        raise
    print(json.dumps(summary, indent=2))
    return 0


def _add_sim(sub: Any) -> None:
    s = sub.add_parser("sim", help="the whole protocol on the simulator, scripted supervisor")
    _protocol_args(s)
    s.add_argument("--durable", action="store_true", help="fsync every commit")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--json", action="store_true", help="only the JSON summary on stdout")
    s.set_defaults(func=cmd_sim)


def _add_teleop(sub: Any) -> None:
    s = sub.add_parser("teleop", help="interactive recording (keyboard on sim, console on dVRK)")
    s.add_argument("--backend", choices=("sim", "dvrk"), default="sim")
    _protocol_args(s)
    s.add_argument("--user", default=None, help="operator name stored with each demo")
    s.add_argument("--step", type=float, default=0.5, help="sim: mm per key press")
    s.add_argument(
        "--view", default="ivs-view.png", help="sim: PNG with the newest frame ('' none)"
    )
    s.add_argument("--arm", default="PSM1", help="dvrk: arm name")
    s.add_argument("--camera", default="opencv:0", help="dvrk: opencv:<device|url> or ros:<topic>")
    s.add_argument("--camera-config", default=None, help="dvrk: TOML/JSON with the affine")
    s.set_defaults(func=cmd_teleop)


def cmd_fiducial(a: argparse.Namespace) -> int:
    from collect.fiducial import FiducialConfig, record, save

    cfg = FiducialConfig(instrument=a.instrument, samples=a.samples, seed=a.seed)
    data = record(cfg, progress=not a.no_progress)
    save(data, a.out)
    import numpy as np

    err = np.linalg.norm(data["tip"] - data["cmd"][:, :2], axis=1)
    print(f"wrote {a.out}: {cfg.samples} samples, tip error vs command mean {err.mean():.2f} mm")
    return 0


def _add_fiducial(sub: Any) -> None:
    s = sub.add_parser("fiducial", help="sim: calibration motion with tracked tip (for CAL)")
    s.add_argument("--instrument", default="A", help="profile name or TOML path")
    s.add_argument("--samples", type=int, default=1800, help="waypoints (the paper: ~1800)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", required=True, help=".npz file to write")
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(func=cmd_fiducial)


_RECORDING_PARSERS: list[Callable[[Any], None]] = [_add_sim, _add_teleop, _add_fiducial]


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ivs-collect`` console script."""
    args = build_parser().parse_args(argv)
    level = (logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except (
        StoreError,
        TerminalError,
        ImportError,
        ValueError,
    ) as e:  # ImportError: a missing backend
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
