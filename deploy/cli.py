"""``ivs-deploy``: evaluate policies in the simulator, replay a trial, serve the robot-PC daemon.

  ivs-deploy eval --policy uncal --instrument A --trials 50 --seed 70000 --json out.json
  ivs-deploy eval --policy ivs --model MODEL.onnx --trials 30 --seed 60000 --plot eval.png
  ivs-deploy replay --policy ivs --model MODEL.onnx --seed 60003 --out trial.mp4
  ivs-deploy plot out/uncal_A.json out/ivs_A.json --out success.png
  ivs-deploy sweep sweeps/example.toml --out out/sweep_example [--engine ray]
  ivs-deploy serve --backend sim|dvrk --model MODEL.onnx
  ivs-deploy register --backend sim --sim-camera mount_left --out registration.toml
  ivs-deploy perceive --backend sim --camera mount_left --out overlay.png

Options follow the convention of all four tools (docs/CLI.md).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path

from deploy.core import conventions as cc
from deploy.core.files import not_a_file, replace_into
from deploy.daemon import add_serve_args
from deploy.policy.preprocess import PX_PER_MM
from deploy.policy.servo import ServoConfig
from deploy.rig.hardware import add_hardware_args
from deploy.sweeps.cli import add_sweep_args
from deploy.trials.eval import EvalConfig, EvalInterrupted, evaluate
from deploy.trials.stats import format_rate
from deploy.vision.tool_tip import ToolTipConfig

PROG = "ivs-deploy"


def format_summary(s: dict) -> str:
    """The human table of an eval summary."""
    rows = [
        ("policy", s["policy"]),
        ("instrument", s["instrument"]),
        ("trials", f"{s['trials']} (seeds {s['seed']}..{s['seed'] + s['trials'] - 1})"),
    ]
    for kind in ("pick", "place", "transfer"):
        k, n = s[f"{kind}s_succeeded"], s[f"{kind}s_attempted"]
        rows.append((f"{kind} success", format_rate(k, n)))
    rows += [
        ("mean transfer time", f"{s['mean_transfer_time_s']:.2f} s"),
        ("sim / wall time", f"{s['sim_time_s']:.0f} s / {s['wall_time_s']:.1f} s"),
    ]
    te = s.get("tip_error", {}).get("all")
    if te:
        rows.append(
            (
                "tip error after approach",
                f"mean {te['mean_mm']:.2f} mm, p95 {te['p95_mm']:.2f}, max {te['max_mm']:.2f}",
            )
        )
    for kind in ("pick", "place"):
        c = s.get(kind)
        if c:
            rows.append(
                (
                    f"{kind} correction",
                    f"{c['mean_updates']:.1f} updates, {c['mean_correction_time_s']:.2f} s, "
                    f"{c['mean_correction_distance_mm']:.2f} mm, {c['correction_timeouts']} timeouts, "
                    f"{c.get('correction_settled', 0)} settled",
                )
            )
    if "update_hz_max" in s:
        rows.append(("update_hz_max", f"{s['update_hz_max']:.1f} Hz"))
    lat = s.get("capture_to_command")
    if lat:
        rows.append(
            (
                "capture to command",
                f"p50 {lat['p50_ms']:.1f} ms, worst p99 {lat['worst_p99_ms']:.1f} ms "
                f"({lat['commands']} commands, loop clock)",
            )
        )
    model = s.get("provenance", {}).get("model")
    if model:
        rows.append(
            (
                "model",
                f"{model['path']} ({model['digest'][:19]}), k {model['k']}, "
                f"omega {model['omega']:.2f}, kappa {model['kappa']}",
            )
        )
    unc = s.get("uncertainty")
    if unc:
        rows.append(
            ("uncertain (mode)", f"{unc.get('on_uncertain')}, {unc.get('uncertain_ticks')} ticks")
        )
        for kind in ("pick", "place"):
            u = unc.get(kind)
            if not u or not u["corrections"]:
                continue
            c = u["confusion"]
            rows.append(
                (
                    f"{kind} flagged x failed",
                    f"{u['flagged']}/{u['corrections']} flagged, {u['held']} held; "
                    f"tp {c['tp']} fp {c['fp']} fn {c['fn']} tn {c['tn']}; "
                    f"precision {_pct(u['precision'])}, recall {_pct(u['recall'])}",
                )
            )
    failed = s.get("failed_seeds")
    if failed is not None:
        shown = ", ".join(map(str, failed[:12])) + (" ..." if len(failed) > 12 else "")
        rows.append(("seeds with a failure", f"{len(failed)}: {shown}" if failed else "none"))
    return cc.table(rows)


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.0f} %"


def _eval_config(a: argparse.Namespace) -> EvalConfig:
    extra = {k: v for k, v in (("omega", a.omega), ("kappa", a.kappa)) if v is not None}
    confirm = getattr(a, "confirm_ticks", None)
    if confirm is not None:
        if confirm < 1:
            raise cc.UsageError(f"--confirm-ticks must be >= 1, got {confirm}")
        extra["confirm_ticks"] = confirm
    for flag, key in (("servo_radius", "radius_mm"), ("time_limit", "time_limit_s")):
        v = getattr(a, flag, None)
        if v is not None:
            if not (math.isfinite(v) and v > 0):
                raise cc.UsageError(
                    f"--{flag.replace('_', '-')} must be a positive number, got {v}"
                )
            extra[key] = v
    for flag, key in (("settle", "settle_s"), ("reapproach", "reapproach_mm")):
        v = getattr(a, flag, None)
        if v is not None:
            if not (math.isfinite(v) and v >= 0):
                raise cc.UsageError(f"--{flag} must be a number >= 0 (0: off), got {v}")
            extra[key] = v
    if a.policy == "ivs" and not a.model:
        raise cc.UsageError("--policy ivs needs --model MODEL.onnx")
    if a.camera and a.perception != "vision":
        raise cc.UsageError("--camera needs --perception vision")
    if getattr(a, "registration", None) and a.perception != "vision":
        raise cc.UsageError("--registration needs --perception vision")
    if getattr(a, "uncertain_ticks", 3) < 1:
        raise cc.UsageError(f"--uncertain-ticks must be >= 1, got {a.uncertain_ticks}")
    if a.policy == "cal" and not a.calibration:
        raise cc.UsageError("--policy cal needs --calibration CAL.onnx")
    for name in ("model", "calibration"):
        path = getattr(a, name)
        why = not_a_file(path) if path else ""
        if why:
            raise FileNotFoundError(f"--{name} {path}: {why}")
    return EvalConfig(
        policy=a.policy,
        instrument=a.instrument,
        trials=getattr(a, "trials", 1),
        seed=a.seed,
        workers=getattr(a, "workers", 1),
        model=a.model,
        ensemble_size=a.ensemble_size,
        calibration=a.calibration,
        perception=a.perception,
        camera=a.camera,
        registration=str(a.registration) if getattr(a, "registration", None) else None,
        on_uncertain=getattr(a, "on_uncertain", "report"),
        uncertain_ticks=getattr(a, "uncertain_ticks", 3),
        extra=extra,
    )


def cmd_eval(a: argparse.Namespace) -> int:
    if a.trials < 1:
        raise cc.UsageError(f"--trials must be >= 1, got {a.trials}")
    cfg = _eval_config(a)
    cc.check_out(a.json, "--json")
    cc.check_out(a.plot, "--plot")
    if a.plot:
        from deploy.trials.plots import pyplot

        pyplot()  # no matplotlib: say so now, not after the trials
    try:
        summary, _ = evaluate(cfg, progress=not a.no_progress)
    except EvalInterrupted as e:  # keep what finished: the table and --json of those trials
        done = e.summary
        cc.emit(done, a.json, lambda: format_summary(done))
        n, first = len(e.trials), cfg.seed
        print(
            f"{PROG}: interrupted after {n} of {e.asked} trials: seeds {first}..{first + n - 1} "
            "are in the table" + (f" and {a.json}" if a.json and str(a.json) != "-" else ""),
            file=sys.stderr,
        )
        return cc.EXIT_INTERRUPTED
    cc.emit(summary, a.json, lambda: format_summary(summary))
    if a.plot:
        from deploy.trials.plots import plot_eval

        cc.note(f"wrote {plot_eval([summary], a.plot)}")
    return 0


def cmd_replay(a: argparse.Namespace) -> int:
    from deploy.trials.replay import ReplayConfig, replay

    for path, flag in ((a.out, "--out"), (a.frame, "--frame"), (a.json, "--json")):
        cc.check_out(path, flag)
    cfg = ReplayConfig(
        out=a.out,
        seed=a.seed,
        eval=_eval_config(a),
        period_s=a.period,
        max_frames=a.max_frames,
        frame_png=a.frame,
        width=a.width,
    )
    r = replay(cfg)
    row = r["row"]
    text = cc.table(
        [
            ("seed", row["seed"]),
            ("transfers", f"{row['transfers_ok']}/{row['transfers_attempted']}"),
            ("failures", ", ".join(row["failures"]) or "none"),
            ("sim time", f"{row['sim_time_s']:.1f} s"),
            ("video", f"{r['out']} ({r['frames']} frames)"),
        ]
    )
    cc.emit(r, a.json, text)
    return 0


def cmd_plot(a: argparse.Namespace) -> int:
    from deploy.trials.plots import plot_eval

    cc.check_out(a.out, "--out")
    summaries = []
    for path in a.results:
        try:
            summaries.append(json.loads(Path(path).read_text()))
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not an eval JSON ({e})") from e
    print(plot_eval(summaries, a.out, a.title))
    return 0


def _registration_summary(reg) -> dict:
    out = {
        "date": reg.date,
        "backend": reg.backend,
        "points": reg.points,
        "samples": reg.samples,
        "rms_px": reg.rms_px,
        "rms_mm": reg.rms_mm,
        "robot_to_px": reg.robot_to_px.tolist(),
        "notes": reg.notes,
    }
    if reg.board_to_px is not None:
        out["board_to_px"] = reg.board_to_px.tolist()
        out["board_residual_mm"] = reg.board_residual_mm
        out["board_to_robot"] = reg.board_to_robot.tolist()
    return out


def cmd_register(a: argparse.Namespace) -> int:
    from deploy.rig.hardware import hardware_config_from_args
    from deploy.rig.register import RegistrationConfig, register

    cc.check_out(a.out, "--out")
    cc.check_out(a.json, "--json")
    try:
        cfg = RegistrationConfig(
            backend=a.backend,
            out=a.out,
            nx=a.nx,
            ny=a.ny,
            approaches=a.approaches,
            speed_mm_s=a.speed,
            max_rms_mm=a.max_rms_mm,
            instrument=a.instrument,
            camera=a.sim_camera,
            seed=a.sim_seed,
            hardware=hardware_config_from_args(a) if a.backend == "dvrk" else None,
        )
    except ValueError as e:
        raise cc.UsageError(str(e)) from None
    bar = None
    if not a.no_progress:
        from tqdm import tqdm

        bar = tqdm(desc="register", unit="point")

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.total = total
            bar.n = done
            bar.refresh()

    try:
        s = _registration_summary(register(cfg, progress=progress))
    finally:
        if bar is not None:
            bar.close()
    rows = [
        ("points / samples", f"{s['points']} / {s['samples']}"),
        ("robot->pixel rms", f"{s['rms_px']:.2f} px ({s['rms_mm']:.3f} mm)"),
    ]
    if "board_residual_mm" in s:
        rows.append(("board layout rms", f"{s['board_residual_mm']:.3f} mm"))
    rows += [("written", str(a.out)), ("notes", s["notes"] or "-")]
    cc.emit(s, a.json, cc.table(rows))
    return 0


def cmd_perceive(a: argparse.Namespace) -> int:
    from deploy.vision.overlay import PerceiveConfig, perceive_overlay

    cc.check_out(a.out, "--out")
    cc.check_out(a.json, "--json")
    r = perceive_overlay(
        PerceiveConfig(
            out=a.out,
            backend=a.backend,
            camera=a.camera,
            instrument=a.instrument,
            seed=a.seed,
            registration=a.registration,
        )
    )
    rows = [
        ("pegs seen", f"{len(r['pegs_seen'])}/12"),
        ("layout rms", f"{r['residual_mm']:.3f} mm"),
        ("blocks", ", ".join(f"peg {b['peg_id']} {b['yaw_deg']:.1f} deg" for b in r["blocks"])),
        ("overlay", str(a.out)),
    ]
    cc.emit(r, a.json, cc.table(rows))
    return 0


def _write_read_back(path: str | Path, text: str, load: Callable[[Path], object]) -> None:
    """Write ``text`` to ``path`` through a temporary file that ``load`` must read back first:
    a file that would not load never replaces what is there, and leaves nothing behind."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    try:
        tmp.write_text(text)
        load(tmp)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    replace_into(tmp, p)


def cmd_dvrk_config(a: argparse.Namespace) -> int:
    """Solve the board's frame on the PSM from three touched corners; write the dVRK config."""
    import dataclasses

    from deploy.robot.board_frame import board_frame
    from deploy.robot.dvrk_connection import DvrkConfig, dvrk_config_toml, load_dvrk_config

    cc.check_out(a.out, "--out")
    cc.check_out(a.json, "--json")
    base = load_dvrk_config(a.base) if a.base else DvrkConfig()
    f = cc.usage_error(lambda: board_frame(a.origin, a.along_x, a.along_y))
    cfg = cc.usage_error(lambda: dataclasses.replace(base, origin_m=f.origin_m, axes=f.axes))
    _write_read_back(a.out, dvrk_config_toml(cfg), load_dvrk_config)
    r = {"out": str(a.out), **dataclasses.asdict(f),
         "z_grasp_m": cfg.z_grasp_m, "z_travel_m": cfg.z_travel_m}  # fmt: skip
    rows = [
        ("origin_m", f"({f.origin_m[0]:.5f}, {f.origin_m[1]:.5f})"),
        ("axes", f"(({f.axes[0][0]:.4f}, {f.axes[0][1]:.4f}), ({f.axes[1][0]:.4f}, "
                 f"{f.axes[1][1]:.4f}))"),
        ("edge lengths off", f"x {f.length_error_mm[0]:+.2f} mm, y {f.length_error_mm[1]:+.2f} mm"),
        ("squareness off", f"{f.squareness_error_deg:+.2f} deg"),
        ("board height", f"{f.board_z_m:.4f} m (the touches spread {f.height_spread_mm:.1f} mm)"),
        ("z_grasp_m / z_travel_m", f"{cfg.z_grasp_m} / {cfg.z_travel_m} (from "
                                   f"{a.base or 'the defaults'}: set them for your blocks)"),
        ("written", a.out),
    ]  # fmt: skip
    cc.emit(r, a.json, cc.table(rows))
    return 0


def cmd_camera_config(a: argparse.Namespace) -> int:
    """Fit the camera's world->pixel affine from points clicked on a frame; write camera.toml."""
    import csv
    import io

    import numpy as np

    from deploy.core.files import read_regular_text
    from deploy.vision.camera import fit_affine, load_camera_config

    cc.check_out(a.out, "--out")
    cc.check_out(a.json, "--json")
    rows = []
    text = read_regular_text(a.points, what="points file")
    for n, row in enumerate(csv.reader(io.StringIO(text)), 1):
        cells = [c.strip() for c in row if c.strip()]
        if not cells or cells[0].startswith("#"):
            continue
        try:
            vals = [float(c) for c in cells]
        except ValueError:
            if n == 1:
                continue  # a header line
            raise ValueError(f"{a.points}:{n}: expected x_mm, y_mm, u_px, v_px numbers") from None
        if len(vals) != 4 or not all(np.isfinite(vals)):
            raise ValueError(f"{a.points}:{n}: expected 4 finite numbers, got {cells}")
        rows.append(vals)
    if len(rows) < 4:
        raise ValueError(f"{a.points}: {len(rows)} points; at least 4 (3 fit, 1 checks it)")
    pts = np.array(rows)
    affine = np.array(fit_affine(pts[:, :2], pts[:, 2:]))
    if abs(np.linalg.det(affine[:, :2])) < 1e-6:
        raise ValueError(f"{a.points}: the points are on a line; spread them over the board")
    resid = pts[:, :2] @ affine[:, :2].T + affine[:, 2] - pts[:, 2:]
    rms_px = float(np.sqrt((resid**2).sum(axis=1).mean()))
    scale = float(np.sqrt(abs(np.linalg.det(affine[:, :2]))))  # px per mm
    rows_toml = ", ".join("[" + ", ".join(repr(float(v)) for v in r) + "]" for r in affine)
    toml = f"affine = [{rows_toml}]\n"
    _write_read_back(a.out, toml, load_camera_config)
    r = {"out": str(a.out), "points": len(pts), "affine": affine.tolist(), "rms_px": rms_px,
         "rms_mm": rms_px / scale, "px_per_mm": scale}  # fmt: skip
    rows_out = [("points", len(pts)), ("px per mm", scale),
                ("residual rms", f"{rms_px:.2f} px ({rms_px / scale:.3f} mm)"),
                ("written", a.out)]  # fmt: skip
    cc.emit(r, a.json, cc.table(rows_out))
    return 0


def cmd_tool_tip(a: argparse.Namespace) -> int:
    """Run the full-frame tool-tip detector (the re-approach's) on a saved frame."""
    import cv2
    import numpy as np

    from deploy.core.files import read_regular
    from deploy.vision.tool_tip import locate_tool_tip

    cc.check_out(a.out, "--out")
    cc.check_out(a.json, "--json")
    cfg = cc.usage_error(
        lambda: ToolTipConfig(shaft_width_mm=a.shaft_width_mm, tip_offset_mm=a.tip_offset_mm)
    )
    if not (a.px_per_mm > 0 and np.isfinite(a.px_per_mm)):
        raise cc.UsageError(f"--px-per-mm must be a positive number, got {a.px_per_mm}")
    data = np.frombuffer(read_regular(a.image, limit=64 << 20, what="image"), np.uint8)
    bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{a.image}: not an image OpenCV can read (PNG, JPEG, ...)")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    det = locate_tool_tip(rgb, a.px_per_mm, cfg)
    r: dict = {"image": str(a.image), "found": det is not None, "px_per_mm": a.px_per_mm}
    if det is not None:
        r.update(tip_px=[float(v) for v in det.uv], axis=[float(v) for v in det.axis],
                 area_px=int(det.area_px))  # fmt: skip
    if a.out is not None:
        if det is not None:
            u, v = (int(round(x)) for x in det.uv)
            end = det.uv + det.axis * 12 * a.px_per_mm
            cv2.line(bgr, (u, v), (int(end[0]), int(end[1])), (0, 255, 255), 2)
            cv2.circle(bgr, (u, v), max(4, int(a.px_per_mm)), (0, 0, 255), 2)
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(a.out), bgr):
            raise OSError(f"--out {a.out}: could not write the overlay")
        r["overlay"] = str(a.out)
    rows = [("image", a.image), ("tool tip", "found" if det else "none in view (refused)")]
    if det is not None:
        rows += [("tip pixel", f"({det.uv[0]:.1f}, {det.uv[1]:.1f})"),
                 ("axis to the base", f"({det.axis[0]:.2f}, {det.axis[1]:.2f})"),
                 ("area", f"{det.area_px} px")]  # fmt: skip
    if a.out is not None:
        rows.append(("overlay", a.out))
    cc.emit(r, a.json, cc.table(rows))
    return 0


def _policy_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", choices=["uncal", "ivs", "cal"], default="uncal", help="policy")
    p.add_argument("--instrument", default="A", help="profile name (A, B, C, ideal) or TOML path")
    p.add_argument("--model", default=None, help="ONNX ensemble for --policy ivs")
    p.add_argument(
        "--ensemble-size", type=int, default=None, help="use the first K members (unset: all)"
    )
    cc.add_termination_overrides(p)
    p.add_argument(
        "--confirm-ticks", type=int, default=None, metavar="N",
        help="a termination vote must hold on N frames in a row (default 1, the paper's rule; "
        "docs/WORLD.md)",
    )  # fmt: skip
    p.add_argument(
        "--servo-radius", type=float, default=None, metavar="MM",
        help="the correction never commands farther than this from the approach point "
        f"(default {ServoConfig.radius_mm:g})",
    )  # fmt: skip
    p.add_argument(
        "--time-limit", type=float, default=None, metavar="S",
        help="a correction without a termination vote by then ends as a timeout "
        f"(default {ServoConfig.time_limit_s:g})",
    )  # fmt: skip
    p.add_argument(
        "--settle", type=float, default=None, metavar="S",
        help="a place correction (ServoConfig.settle_subtasks) whose moves stay within "
        "ServoConfig.settle_mm for this long ends as settled and completes from there "
        f"(default {ServoConfig.settle_s:g}; 0: off)",
    )  # fmt: skip
    p.add_argument(
        "--reapproach", type=float, default=None, metavar="MM",
        help="before a pick correction, a tool tip seen in the full frame farther than this "
        "from its setpoint is brought back by a shift of the setpoint (docs/DEPLOY.md, "
        f"\"Re-approach\"; default {ServoConfig.reapproach_mm:g}; 0: off)",
    )  # fmt: skip
    p.add_argument("--calibration", default=None, help="ONNX calibration model for --policy cal")
    p.add_argument(
        "--perception",
        choices=["truth", "vision"],
        default="vision",
        help="coarse planner's view: RGB-D localisation, or the judge's poses + noise "
        "(the view the README's tables were measured with; docs/PERCEPTION.md)",
    )
    p.add_argument(
        "--camera", default=None, help="camera profile (name or TOML) for --perception vision"
    )
    p.add_argument(
        "--registration",
        default=None,
        help="registration TOML (ivs-deploy register): its board_to_px is the vision prior",
    )
    p.add_argument(
        "--on-uncertain",
        choices=["hold", "report", "ignore"],
        default="report",
        help="the model's safety signal: hold (stop the correction as 'uncertain'), "
        "report (only record it) or ignore",
    )
    p.add_argument(
        "--uncertain-ticks",
        type=int,
        default=3,
        help="consecutive uncertain ticks before --on-uncertain hold acts",
    )


def build_parser() -> argparse.ArgumentParser:
    ap = cc.parser(PROG, __doc__)
    sub = cc.subparsers(ap)
    e = sub.add_parser("eval", help="run N peg-transfer trials in the simulator")
    _policy_args(e)
    e.add_argument("--trials", type=int, default=10, help="number of trials")
    e.add_argument("--seed", type=int, default=0, help="trial i uses seed + i")
    e.add_argument("--workers", type=int, default=0, help="processes (0 = all cores)")
    e.add_argument("--plot", type=Path, default=None, help="also draw the rates here (PNG)")
    cc.add_json(e, "the summary, provenance and per-trial rows")
    cc.add_no_progress(e)
    e.set_defaults(func=cmd_eval)

    r = sub.add_parser("replay", help="re-run one eval trial and render it as a video")
    _policy_args(r)
    r.add_argument("--seed", type=int, default=0, help="the trial's seed (eval's per-trial row)")
    r.add_argument("--out", type=Path, required=True, help="video to write (.mp4, .gif or .png)")
    r.add_argument("--frame", type=Path, default=None, help="also write one frame as PNG")
    r.add_argument("--period", type=float, default=0.25, help="simulated s between frames")
    r.add_argument("--max-frames", type=int, default=None, help="keep the first N frames")
    r.add_argument("--width", type=int, default=416, help="video width in px")
    cc.add_json(r, "the trial's row")
    r.set_defaults(func=cmd_replay)

    p = sub.add_parser("plot", help="draw the rates of one or more eval JSON files")
    p.add_argument("results", nargs="+", help="JSON files written by `ivs-deploy eval --json`")
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.add_argument("--title", default=None, help="plot title")
    p.set_defaults(func=cmd_plot)

    add_serve_args(sub)
    add_sweep_args(sub)

    g = sub.add_parser("register", help="fit the camera<->robot map from a ball on the shaft")
    g.add_argument("--backend", choices=["sim", "dvrk"], default="sim", help="robot + camera")
    g.add_argument("--out", type=Path, default=Path("registration.toml"), help="TOML to write")
    g.add_argument("--nx", type=int, default=5, help="grid columns")
    g.add_argument("--ny", type=int, default=4, help="grid rows")
    g.add_argument("--approaches", type=int, choices=[2, 4], default=4, help="arrivals per point")
    g.add_argument("--speed", type=float, default=10.0, help="move speed, mm/s (at most 30)")
    g.add_argument("--max-rms-mm", type=float, default=0.8, help="refuse a worse fit")
    g.add_argument("--instrument", default="A", help="sim: instrument profile name or TOML")
    g.add_argument("--sim-camera", default=None, help="sim: camera profile name or TOML")
    g.add_argument("--sim-seed", type=int, default=0, help="sim: episode seed")
    add_hardware_args(g)
    cc.add_no_progress(g)
    cc.add_json(g, "the fitted maps and residuals")
    g.set_defaults(func=cmd_register)

    d = sub.add_parser(
        "dvrk-config", help="the board's frame on the PSM from three touched corners -> dVRK config"
    )
    for flag, what in (("--origin", "the board's origin corner"),
                       ("--along-x", "the corner along the board's x edge (101.4 mm)"),
                       ("--along-y", "the corner along the board's y edge (63.0 mm)")):  # fmt: skip
        d.add_argument(
            flag, type=float, nargs=3, required=True, metavar=("X", "Y", "Z"),
            help=f"PSM position (measured_cp, m) of the tool tip touching {what}",
        )  # fmt: skip
    d.add_argument(
        "--base", default=None,
        help="dVRK config TOML whose other fields are kept (unset: the defaults)",
    )  # fmt: skip
    d.add_argument("--out", type=Path, default=Path("psm.toml"), help="dVRK config TOML to write")
    cc.add_json(d, "the frame and what the touches say of it")
    d.set_defaults(func=cmd_dvrk_config)

    k = sub.add_parser(
        "camera-config", help="fit the camera's world->pixel affine from clicked points"
    )
    k.add_argument(
        "points", help="CSV of x_mm, y_mm, u_px, v_px: board points and where a frame shows them"
    )
    k.add_argument("--out", type=Path, default=Path("camera.toml"), help="camera config to write")
    cc.add_json(k, "the fit and its residual")
    k.set_defaults(func=cmd_camera_config)

    t = sub.add_parser(
        "tool-tip", help="find the instrument's tip in a saved frame (the re-approach's detector)"
    )
    t.add_argument("image", help="a frame from your camera (PNG, JPEG, ...)")
    t.add_argument(
        "--px-per-mm", type=float, default=PX_PER_MM, help="the camera's scale at the board"
    )
    t.add_argument(
        "--shaft-width-mm",
        type=float,
        default=ToolTipConfig.shaft_width_mm,
        help="the shaft's diameter seen from above",
    )
    t.add_argument(
        "--tip-offset-mm", type=float, default=ToolTipConfig.tip_offset_mm,
        help="from the end of the full-width shaft section to the tip",
    )  # fmt: skip
    t.add_argument("--out", type=Path, default=None, help="draw the detection here (PNG)")
    cc.add_json(t, "the detection")
    t.set_defaults(func=cmd_tool_tip)

    v = sub.add_parser("perceive", help="localise pegs and blocks in one frame, draw an overlay")
    v.add_argument(
        "--backend", choices=["sim", "dvrk"], default="sim",
        help="frame source: a rendered sim scene, or one frame of the robot's RGB-D camera",
    )  # fmt: skip
    v.add_argument(
        "--camera", default=None,
        help="sim: camera profile name or TOML; dvrk: realsense, zivid or rgbd:COLOUR,DEPTH,INFO",
    )  # fmt: skip
    v.add_argument("--instrument", default="A", help="sim instrument profile")
    v.add_argument("--seed", type=int, default=0, help="sim scene seed")
    v.add_argument(
        "--registration", type=Path, default=None, help="registration TOML: its board_to_px prior"
    )
    v.add_argument("--out", type=Path, default=Path("overlay.png"), help="PNG to write")
    cc.add_json(v, "what was found")
    v.set_defaults(func=cmd_perceive)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ivs-deploy`` console script."""
    return cc.run(PROG, build_parser, argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
