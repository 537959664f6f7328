"""``ivs-collect``: record, inspect, verify and look at demo stores.

  ivs-collect info STORE [--json PATH]   episodes per subtask and peg, frames, size on disk
  ivs-collect verify STORE [--quick]     check every invariant; exit 1 naming the problem
  ivs-collect view STORE [--episode I] --out sheet.png|anim.gif   an episode's frames, drawn on
  ivs-collect bench [--source sim]       compression and write speed on full-size frames
  ivs-collect sim --out STORE ...        the whole protocol with the scripted supervisor
  ivs-collect teleop --backend sim|dvrk --out STORE ...   interactive recording
  ivs-collect fiducial --out CAL.npz     sim: calibration motion with the tracked tip (for CAL)

Options follow the convention of all four tools (docs/CLI.md).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from collect.lock import read_holder
from collect.schema import SUBTASKS

try:
    from collect.store import DemoReader, check_store, store_size_bytes
except ModuleNotFoundError as e:  # the store's libraries are missing: say so in one line at main()
    if e.name not in ("zarr", "numcodecs"):
        raise
    _MISSING_STORE_LIBRARY: str | None = e.name
else:
    _MISSING_STORE_LIBRARY = None
from deploy.core import conventions as cc
from deploy.vision.camera import CAMERA_SPEC_HELP

if TYPE_CHECKING:
    from collect.protocol import ProtocolConfig

PROG = "ivs-collect"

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
    cc.emit(s, a.json, lambda: format_summary(s))
    return 0


def cmd_verify(a: argparse.Namespace) -> int:
    bar = None
    if not a.quick and not a.no_progress:
        from tqdm import tqdm

        bar = tqdm(desc=f"verify {a.store}", unit="ep", file=sys.stderr)

    def tick(i: int, n: int) -> None:
        bar.total = n
        bar.update(1)

    try:
        report = check_store(
            a.store, deep=not a.quick, on_episode=tick if bar is not None else None
        )
    finally:
        if bar is not None:
            bar.close()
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
    print(f"{PROG}: error: {report.path}: {len(report.errors)} problem(s)", file=sys.stderr)
    return 1


def cmd_view(a: argparse.Namespace) -> int:
    from collect.view import ViewConfig, render_episode

    r = render_episode(
        ViewConfig(
            store=Path(a.store), out=a.out, episode=a.episode, columns=a.columns,
            max_frames=a.max_frames, tile_px=a.tile_px, crop_mm=a.crop_mm,
        )
    )  # fmt: skip
    cc.emit(r, a.json, f"{r['title']}\nwrote {r['out']} ({r['drawn']} frames drawn)")
    return 0


def cmd_bench(a: argparse.Namespace) -> int:
    from collect.bench import format_bench, run_bench

    result = run_bench(a.source, a.frames, a.episodes, a.frames_per_episode, a.seed)
    cc.emit(result, a.json, lambda: format_bench(result))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = cc.parser(PROG, __doc__)
    sub = cc.subparsers(p)

    s = sub.add_parser("info", help="summarise a demo store")
    s.add_argument("store", help="demo store directory")
    cc.add_json(s, "the summary")
    s.set_defaults(func=cmd_info)

    s = sub.add_parser("verify", help="check every invariant of a demo store")
    s.add_argument("store", help="demo store directory")
    s.add_argument("--quick", action="store_true", help="metadata only; skip decoding the data")
    cc.add_no_progress(s)
    s.set_defaults(func=cmd_verify)

    s = sub.add_parser("view", help="draw one episode: contact sheet (PNG) or animation (GIF)")
    s.add_argument("store", help="demo store directory")
    s.add_argument("--episode", type=int, default=0, help="episode index (negative: from the end)")
    s.add_argument("--out", type=Path, required=True, help="picture to write (.png or .gif)")
    s.add_argument("--columns", type=int, default=6, help="contact sheet: frames per row")
    s.add_argument("--max-frames", type=int, default=24, help="frames drawn, spread evenly")
    s.add_argument("--tile-px", type=int, default=240, help="width of one frame in px")
    s.add_argument(
        "--crop-mm", type=float, default=15.0, help="mm shown each side of the target (0: all)"
    )
    cc.add_json(s, "what was drawn")
    s.set_defaults(func=cmd_view)

    s = sub.add_parser("bench", help="measure compression and write speed")
    s.add_argument("--source", choices=("synthetic", "sim"), default="synthetic", help="frames")
    s.add_argument("--frames", type=int, default=24, help="distinct frames to generate")
    s.add_argument("--episodes", type=int, default=10, help="episodes to write")
    s.add_argument("--frames-per-episode", type=int, default=12, help="frames per episode")
    s.add_argument("--seed", type=int, default=0, help="seed of the generated frames")
    cc.add_json(s, "the measurements")
    s.set_defaults(func=cmd_bench)

    for add in _RECORDING_PARSERS:
        add(sub)
    return p


def _protocol_args(s: argparse.ArgumentParser, instrument_help: str) -> None:
    s.add_argument("--out", required=True, help="demo store to create or resume")
    s.add_argument("--instrument", default=None, help=instrument_help)
    s.add_argument("--reps", type=int, default=15, help="demonstrations per peg and subtask")
    s.add_argument("--seed", type=int, default=0, help="base seed of the scenes")
    s.add_argument("--pegs", default="0-11", help="target pegs, e.g. 0-11 or 0,3,7")
    s.add_argument("--subtasks", default="pick,place", help="subtasks to record, comma-separated")
    s.add_argument(
        "--allow-mixed", action="store_true",
        help="resume a store recorded with another instrument (a policy fitted on the mix learns "
        "neither)",
    )  # fmt: skip


def _pegs(text: str) -> tuple[int, ...]:
    out: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.partition("-")
            out += range(int(lo), int(hi or lo) + 1)
    except ValueError:
        raise cc.UsageError(f"--pegs {text!r}: expected ids like 0-11 or 0,3,7") from None
    return tuple(out)


def _protocol(a: argparse.Namespace) -> ProtocolConfig:
    from collect.protocol import ProtocolConfig

    return ProtocolConfig(
        reps=a.reps, seed=a.seed, pegs=_pegs(a.pegs), subtasks=tuple(a.subtasks.split(","))
    )


def cmd_sim(a: argparse.Namespace) -> int:
    from collect.record import SimRecordConfig, record_sim
    from collect.sim_backend import SimStageConfig

    stage = None
    over: dict = {}
    if a.start_radius is not None:
        if not (a.start_radius > 0 and a.start_radius <= 20):
            raise cc.UsageError(f"--start-radius {a.start_radius}: expected 0 < MM <= 20")
        over["start_radius_mm"] = a.start_radius
    if a.start_spread is not None:
        over["start_spread"] = a.start_spread
    if a.pick_across is not None:
        if not (0 <= a.pick_across <= 1):
            raise cc.UsageError(f"--pick-across {a.pick_across}: expected 0 <= SHARE <= 1")
        over["pick_across_share"] = a.pick_across
    if over:
        stage = SimStageConfig(**over)
    cfg = cc.usage_error(lambda: SimRecordConfig(
        out=Path(a.out), instrument=a.instrument or "A", protocol=_protocol(a), stage=stage,
        durable=a.durable, progress=not a.no_progress, allow_mixed=a.allow_mixed,
    ))  # fmt: skip
    summary = record_sim(cfg)
    cc.emit(summary, a.json, lambda: _session_table(summary))
    return 0 if summary["session"]["complete"] else 1


def _session_table(summary: dict[str, Any]) -> str:
    """A recording session's summary as a table (the JSON has every field)."""
    rows = [(k, v) for k, v in summary.items() if k not in ("progress", "session")]
    rows += [(f"session {k}", v) for k, v in summary.get("session", {}).items()]
    text = cc.table([(k, v) for k, v in rows if not isinstance(v, (dict, list)) or k == "frames"])
    return (summary.get("progress", "") + "\n" + text).strip()


def cmd_teleop(a: argparse.Namespace) -> int:
    from collect.record import TeleopConfig, record_teleop

    dvrk = None
    if a.backend == "dvrk":
        import dataclasses

        from collect.dvrk_backend import DvrkRecorderConfig, _default_dvrk
        from deploy.robot.dvrk_connection import load_dvrk_config

        if not a.instrument:
            raise cc.UsageError("--backend dvrk needs --instrument NAME (its label in the store)")
        d = _default_dvrk()
        if a.dvrk_config:
            d = dataclasses.replace(load_dvrk_config(a.dvrk_config), node_name=d.node_name,
                                    home_on_connect=False)  # fmt: skip
        dvrk = DvrkRecorderConfig(
            instrument=a.instrument, dvrk=dataclasses.replace(d, arm=a.arm or d.arm)
        )
    cfg = TeleopConfig(
        out=Path(a.out), backend=a.backend, instrument=a.instrument or "A", protocol=_protocol(a),
        user=a.user, step_mm=a.step, view_png=Path(a.view) if a.view else None, dvrk=dvrk,
        camera=a.camera, camera_config=_camera_config(a),
        allow_mixed=a.allow_mixed, dry_run=a.dry_run,
    )  # fmt: skip
    if a.dry_run and a.backend != "dvrk":
        raise cc.UsageError("--dry-run is for --backend dvrk (the sim backend is already a sim)")
    summary = record_teleop(cfg)
    cc.emit(summary, a.json, lambda: _session_table(summary))
    return 0


def _camera_config(a: argparse.Namespace) -> Path | None:
    """--camera-config or --registration (both name the file with the camera's affine)."""
    if a.camera_config and a.registration:
        raise cc.UsageError("give --camera-config or --registration, not both")
    path = a.registration or a.camera_config
    return Path(path) if path else None


def _across_default() -> float:
    from collect.sim_backend import SimStageConfig

    return SimStageConfig.pick_across_share


def _add_sim(sub: Any) -> None:
    s = sub.add_parser("sim", help="the whole protocol on the simulator, scripted supervisor")
    _protocol_args(s, "profile name (A, B, C, ideal) or TOML path (A when not given)")
    s.add_argument("--durable", action="store_true", help="fsync every commit")
    s.add_argument(
        "--start-radius", type=float, default=None, metavar="MM",
        help="each demonstration starts uniformly within this many mm of its goal (default: 12; "
        "the paper's protocol is 5)",
    )  # fmt: skip
    s.add_argument(
        "--start-spread", choices=["area", "radius"], default=None,
        help="starts uniform over the disc (area, the default) or in distance to the goal "
        "(radius: as many near the goal as far out)",
    )  # fmt: skip
    s.add_argument(
        "--pick-across", type=float, default=None, metavar="SHARE",
        help="share of pick demonstrations that start across the block, on the jaws' axis 6-14 mm "
        f"in from the grasp point, instead of in the disc (0-1; default: {_across_default():g}; "
        "0 records disc starts only, docs/WORLD.md)",
    )  # fmt: skip
    cc.add_no_progress(s)
    cc.add_json(s, "the session summary")
    s.set_defaults(func=cmd_sim, resumable=True)  # Ctrl-C says: rerun to resume


def _add_teleop(sub: Any) -> None:
    s = sub.add_parser("teleop", help="interactive recording (keyboard on sim, console on dVRK)")
    s.add_argument("--backend", choices=("sim", "dvrk"), default="sim", help="robot + camera")
    _protocol_args(
        s, "sim: profile name or TOML path (A when not given); dvrk: the instrument's label "
        "in the store (required)",
    )  # fmt: skip
    s.add_argument("--user", default=None, help="operator name stored with each demo")
    s.add_argument("--step", type=float, default=0.5, help="sim: mm per key press")
    s.add_argument(
        "--view", default="ivs-view.png", help="sim: PNG with the newest frame ('' none)"
    )
    s.add_argument("--arm", default=None, help="dvrk: arm name, overrides --dvrk-config (PSM1)")
    s.add_argument(
        "--dvrk-config", default=None,
        help="dvrk: TOML with DvrkConfig fields, the board<->PSM frame map (docs/DEPLOY.md); "
        "without it the identity map is used",
    )  # fmt: skip
    s.add_argument("--camera", default="opencv:0", help="dvrk: " + CAMERA_SPEC_HELP)
    s.add_argument(
        "--camera-config", default=None,
        help="dvrk: TOML/JSON with the affine, or the registration TOML of `ivs-deploy register` "
        "(its robot_to_px)",
    )  # fmt: skip
    s.add_argument(
        "--registration", default=None,
        help="dvrk: the registration TOML of `ivs-deploy register` (same as --camera-config FILE)",
    )  # fmt: skip
    s.add_argument(
        "--dry-run", action="store_true",
        help="dvrk: record from the in-package fake arm (deploy.robot.fake_dvrk), e.g. with --camera fake",
    )  # fmt: skip
    cc.add_json(s, "the session summary")
    s.set_defaults(func=cmd_teleop)


def cmd_fiducial(a: argparse.Namespace) -> int:
    from collect.fiducial import FiducialConfig, record, save

    cc.check_out(a.out, "--out")
    cc.check_out(a.json, "--json")
    cfg = FiducialConfig(instrument=a.instrument, samples=a.samples, seed=a.seed)
    data = record(cfg, progress=not a.no_progress)
    save(data, a.out)
    import numpy as np

    err = np.linalg.norm(data["tip"] - data["cmd"][:, :2], axis=1)
    r = {"out": str(a.out), "samples": cfg.samples, "tip_error_mean_mm": float(err.mean())}
    cc.emit(r, a.json, f"wrote {a.out}: {cfg.samples} samples, tip error vs command mean "
            f"{err.mean():.2f} mm")  # fmt: skip
    return 0


def _add_fiducial(sub: Any) -> None:
    s = sub.add_parser("fiducial", help="sim: calibration motion with tracked tip (for CAL)")
    s.add_argument("--instrument", default="A", help="profile name or TOML path")
    s.add_argument("--samples", type=int, default=1800, help="waypoints (the paper: ~1800)")
    s.add_argument("--seed", type=int, default=0, help="seed of the calibration motion")
    s.add_argument("--out", required=True, help=".npz file to write")
    cc.add_no_progress(s)
    cc.add_json(s, "the summary")
    s.set_defaults(func=cmd_fiducial)


_RECORDING_PARSERS: list[Callable[[Any], None]] = [_add_sim, _add_teleop, _add_fiducial]


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ivs-collect`` console script."""
    if _MISSING_STORE_LIBRARY is not None:
        print(
            f"{PROG}: error: the demo store needs {_MISSING_STORE_LIBRARY} "
            "(pip install -e '.[collect]'), and zarr 3 needs Python >= 3.11 "
            f"(this is {sys.version_info[0]}.{sys.version_info[1]}); on ROS 2 Humble record on "
            "a Jazzy PC (docs/ROBOT_PC.md)",
            file=sys.stderr,
        )
        return 1
    return cc.run(PROG, build_parser, argv)


if __name__ == "__main__":
    sys.exit(main())
