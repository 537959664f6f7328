"""Evaluate a policy over many independent trials in the simulator, using all cores."""

from __future__ import annotations

import errno
import hashlib
import logging
import multiprocessing as mp
import os
import signal
import stat
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from deploy.core.files import MAX_MODEL_BYTES, FileTooLarge, NotARegularFile, file_kind
from deploy.core.interfaces import Clock
from deploy.policy.coarse import CoarsePolicy
from deploy.rig.sim import SimSession
from deploy.trials.config import EvalConfig
from deploy.trials.stats import rate_with_interval
from deploy.trials.trial import TrialResult, run_trial, summarize

log = logging.getLogger(__name__)


def _make_corrector(cfg: EvalConfig, session: SimSession) -> Callable | None:
    if cfg.policy == "ivs":
        from deploy.trials.correctors import make_ivs_corrector  # onnxruntime only when needed

        return make_ivs_corrector(cfg, session)
    return None


def _compensator(cfg: EvalConfig, session: SimSession):
    if cfg.policy == "cal":
        from deploy.trials.correctors import make_compensator

        return make_compensator(cfg, session)
    return None


def _registered_prior(cfg: EvalConfig) -> np.ndarray | None:
    if cfg.registration is None:
        return None
    from deploy.vision.registration import load_registration

    reg = load_registration(cfg.registration)
    if reg.board_to_px is None:
        raise ValueError(f"{cfg.registration}: no board_to_px (register with a height image)")
    return reg.board_to_px


def run_one_trial(
    cfg: EvalConfig,
    seed: int,
    wrap_clock: Callable[[SimSession], Clock] | None = None,
) -> tuple[TrialResult, list[dict]]:
    """One trial in a fresh world. Returns the trial and the tip-error probes.

    ``wrap_clock(session)`` replaces the session's clock before anything uses it (``replay``
    records the camera through ``deploy.vision.video.FrameGrabClock``); the trial is the same."""
    session = SimSession.make(
        cfg.instrument,
        seed,
        render=cfg.policy == "ivs" or bool(wrap_clock),
        perception=cfg.perception,
        camera=cfg.camera,
        prior=_registered_prior(cfg),
    )
    if wrap_clock is not None:
        session.clock = wrap_clock(session)
    coarse = CoarsePolicy(session.robot, session.clock, cfg.coarse, _compensator(cfg, session))
    inner = _make_corrector(cfg, session)
    probes: list[dict] = []
    judge = session.world.judge

    def corrector(kind: str, peg: int, peg_xy: np.ndarray):
        if cfg.probe_tip_error:
            tip, tgt = judge.tip_pose(), coarse.last_target
            probes.append(
                {
                    "kind": kind,
                    "error_mm": judge.tip_error().tolist(),
                    "target_error_mm": None if tgt is None else [tip.x - tgt.x, tip.y - tgt.y],
                }
            )
        return inner(kind, peg, peg_xy) if inner else None

    trial = run_trial(coarse, session.clock, session.perceive, session.referee, seed, corrector)
    return trial, probes


def _worker(args: tuple[EvalConfig, int]) -> tuple[TrialResult, list[dict]]:
    cfg, seed = args
    return run_one_trial(cfg, seed)


def _init_worker(level: int) -> None:
    """Workers log at the parent's level (a spawned process starts unconfigured) and leave
    Ctrl-C to the parent: the terminal sends SIGINT to the whole process group, and the parent
    alone decides what an interrupt keeps (``EvalInterrupted``); a worker that took it too would
    die printing its own traceback."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger().setLevel(level)


class EvalInterrupted(KeyboardInterrupt):
    """Ctrl-C during `evaluate` after at least one trial finished: ``summary`` and ``trials``
    are those of the finished trials, which are the first seeds in order (``summary
    ["interrupted"]`` says how many of how many)."""

    def __init__(self, summary: dict, trials: list[TrialResult], asked: int) -> None:
        super().__init__(f"interrupted after {len(trials)} of {asked} trials")
        self.summary, self.trials, self.asked = summary, trials, asked


def evaluate(cfg: EvalConfig, progress: bool = True) -> tuple[dict, list[TrialResult]]:
    """Run ``cfg.trials`` trials (in parallel) and summarise them."""
    t0 = time.perf_counter()
    prov = provenance(cfg)  # also refuses a missing profile or model before any trial runs
    seeds = [cfg.seed + i for i in range(cfg.trials)]
    workers = cfg.workers or min(os.cpu_count() or 1, cfg.trials)
    results: list[tuple[TrialResult, list[dict]]] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.trials, desc=f"{cfg.policy}@{Path(cfg.instrument).stem}", unit="trial")
    try:
        if workers <= 1:
            for s in seeds:
                results.append(run_one_trial(cfg, s))
                if bar:
                    bar.update()
        else:
            ctx = mp.get_context("spawn" if cfg.policy == "ivs" else "fork")
            level = logging.getLogger().getEffectiveLevel()
            with ctx.Pool(workers, initializer=_init_worker, initargs=(level,)) as pool:
                for r in pool.imap(_worker, [(cfg, s) for s in seeds]):  # in seed order
                    results.append(r)
                    if bar:
                        bar.update()
    except KeyboardInterrupt:  # the pool is terminated on the way out of its block
        if not results:
            raise
        summary = summarize_cell(cfg, results, time.perf_counter() - t0, prov)
        summary["interrupted"] = {"trials_done": len(results), "trials_asked": cfg.trials}
        raise EvalInterrupted(summary, [r[0] for r in results], cfg.trials) from None
    finally:
        if bar:
            bar.close()
    summary = summarize_cell(cfg, results, time.perf_counter() - t0, prov)
    return summary, [r[0] for r in results]


def summarize_cell(
    cfg: EvalConfig,
    results: list[tuple[TrialResult, list[dict]]],
    wall_time_s: float,
    prov: dict,
) -> dict:
    """The summary of one cell from its trials and their tip-error probes, in seed order: rates,
    intervals, corrections, uncertainty, per-trial rows and ``prov`` (see :func:`provenance`).
    ``ivs-deploy eval`` and ``ivs-deploy sweep`` both summarise through this function."""
    trials = [r[0] for r in results]
    summary = summarize(cfg.policy, Path(cfg.instrument).stem, cfg.seed, trials, wall_time_s)
    probes = [p for r in results for p in r[1]]
    if probes:
        summary["tip_error"] = tip_error_stats(probes)
    summary.update(correction_stats(trials))
    if cfg.policy == "ivs":
        summary["uncertainty"] = uncertainty_stats(trials)
        summary["uncertainty"]["on_uncertain"] = cfg.on_uncertain
        summary["uncertainty"]["uncertain_ticks"] = cfg.uncertain_ticks
    summary["intervals"] = rate_intervals(summary)
    summary["trial_rows"] = [trial_row(t) for t in trials]
    summary["failed_seeds"] = [r["seed"] for r in summary["trial_rows"] if r["failures"]]
    summary["provenance"] = prov
    return summary


def rate_intervals(summary: dict) -> dict:
    """95 % Wilson intervals of the pick, place and transfer rates."""
    return {
        kind: rate_with_interval(summary[f"{kind}s_succeeded"], summary[f"{kind}s_attempted"])
        for kind in ("pick", "place", "transfer")
    }


def trial_row(t: TrialResult) -> dict:
    """One trial as a row: seed, transfers ok / attempted, and what went wrong (in order)."""
    failures = []
    for tr in t.transfers:
        for sub in tr.subtasks:
            status = (sub.correction or {}).get("status")
            if not sub.success:
                why = f" ({status})" if status and status != "done" else ""
                failures.append(f"{sub.kind} {tr.src_peg}->{tr.dst_peg}{why}")
    return {
        "seed": t.seed,
        "transfers_ok": sum(tr.success for tr in t.transfers),
        "transfers_attempted": len(t.transfers),
        "sim_time_s": round(t.sim_time_s, 2),
        "failures": failures,
    }


def file_digest(path: str | Path, limit: int = MAX_MODEL_BYTES) -> str:
    """``sha256:<hex>`` of a regular file's bytes (a FIFO or device raises ``NotARegularFile``
    instead of blocking or reading forever; more than ``limit`` bytes raises ``FileTooLarge``)."""
    h = hashlib.sha256()
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise NotARegularFile(errno.EINVAL, f"{path}: is {file_kind(mode)}, not a regular file")
    with os.fdopen(fd, "rb") as f:
        total = 0
        for block in iter(lambda: f.read(1 << 20), b""):
            total += len(block)
            if total > limit:
                raise FileTooLarge(errno.EFBIG, f"{path}: larger than {limit} bytes")
            h.update(block)
    return "sha256:" + h.hexdigest()


def _profile_path(instrument: str) -> Path:
    from sim2d.profile import PROFILE_DIR  # the sim backend is the only one eval runs on

    shipped = PROFILE_DIR / f"{instrument}.toml"
    is_name = "/" not in instrument and not instrument.endswith(".toml")
    return shipped if is_name and shipped.exists() else Path(instrument)


def provenance(cfg: EvalConfig) -> dict:
    """What produced this result: code, profile, model and its query parameters, seeds."""
    from deploy.core.conventions import version_string
    from sim2d.profile import load_profile

    load_profile(cfg.instrument)  # raises naming the profile when it does not exist or is bad
    profile = _profile_path(cfg.instrument)
    out: dict = {
        "code_version": version_string("ivs"),
        "policy": cfg.policy,
        "profile": {"name": Path(cfg.instrument).stem, "path": str(profile)},
        "seeds": [cfg.seed, cfg.seed + cfg.trials - 1] if cfg.trials else [],
        "perception": _perception(cfg),
    }
    if profile.exists():
        out["profile"]["digest"] = file_digest(profile)
    if cfg.policy == "ivs" and cfg.model:
        from deploy.policy.onnx_policy import OnnxEnsemble

        pol = OnnxEnsemble(
            cfg.model,
            members=cfg.ensemble_size,
            omega=cfg.extra.get("omega"),
            kappa=cfg.extra.get("kappa"),
            warmup=0,
        )
        refuse_untrained_heads(pol)
        out["model"] = {
            "path": str(cfg.model),
            "digest": file_digest(cfg.model),
            "k": pol.members,
            "omega": pol.omega,
            "kappa": pol.kappa,
            "uncertainty": pol.uncertainty_summary(),
        }
    if cfg.policy == "cal" and cfg.calibration:
        out["calibration"] = {"path": str(cfg.calibration), "digest": file_digest(cfg.calibration)}
    return out


def refuse_untrained_heads(policy: object) -> None:
    """Raise ``ValueError`` if the model has a head that never trained: every trial runs both
    pick and place, so a model exported with ``--allow-partial`` from a picks-only run is
    refused before any trial, not found out by a servo that holds."""
    untrained = sorted(getattr(policy, "untrained_heads", frozenset()) or ())
    if untrained:
        raise ValueError(
            f"model {getattr(policy, 'path', '?')}: its {' and '.join(untrained)} head(s) never"
            " trained (exported with --allow-partial); eval runs every subtask, so it refuses"
            " this model: train on demonstrations of every subtask"
        )


def _perception(cfg: EvalConfig) -> dict:
    """How the coarse planner perceives the scene in the simulator."""
    from sim2d.world import SimConfig

    if cfg.perception == "vision":
        from sim2d import load_camera_profile

        cam = load_camera_profile(cfg.camera)  # refuses a bad profile before any trial runs
        _registered_prior(cfg)  # refuses a bad registration before any trial runs
        return {
            "mode": "vision",
            "camera": cam.name,
            "camera_profile": cam.to_toml(),
            "registration": cfg.registration,
        }
    c = SimConfig()
    return {
        "mode": "sim-rgbd",
        "sigma_mm": c.perception_sigma_mm,
        "yaw_sigma_deg": c.perception_yaw_sigma_deg,
    }


def tip_error_stats(probes: list[dict]) -> dict:
    """At the end of each approach: true tip vs encoder (``mean_mm``, p95, max) and true tip vs
    where the planner wanted it (``target_mean_mm``, p95: what a calibration improves), per
    subtask and overall."""
    out = {}
    for kind in ("pick", "place", "all"):
        sel = [p for p in probes if kind in ("all", p["kind"])]
        e = np.array([np.hypot(*p["error_mm"]) for p in sel])
        t = np.array([np.hypot(*p["target_error_mm"]) for p in sel if p.get("target_error_mm")])
        if len(e):
            out[kind] = {
                "n": int(len(e)),
                "mean_mm": float(e.mean()),
                "p95_mm": float(np.percentile(e, 95)),
                "max_mm": float(e.max()),
            }
            if len(t):
                out[kind]["target_mean_mm"] = float(t.mean())
                out[kind]["target_p95_mm"] = float(np.percentile(t, 95))
    return out


def correction_stats(trials: list[TrialResult]) -> dict:
    """Per subtask: mean corrective updates, time, distance, how many corrections ran to the
    time limit (``timeout``) or ended converged without a vote (``settled``), and how many began
    with a re-approach (``reapproached``: the tip seen too far from the setpoint)."""
    out: dict = {}
    done = [s for t in trials for tr in t.transfers for s in tr.subtasks if s.correction]
    cycles = [s.correction["cycle_p50_ms"] for s in done if s.correction.get("cycle_p50_ms")]
    if cycles:
        # 1 / wall time of one capture-preprocess-infer-command cycle (median over corrections).
        out["update_hz_max"] = 1e3 / float(np.median(cycles))
    lat = [s.correction for s in done if s.correction.get("latency_n")]
    if lat:
        # capture-to-command on the loop clock: the median correction's p50, the worst p99 and max
        out["capture_to_command"] = {
            "corrections": len(lat),
            "commands": int(sum(c["latency_n"] for c in lat)),
            "p50_ms": float(np.median([c["latency_p50_ms"] for c in lat])),
            "worst_p99_ms": float(max(c["latency_p99_ms"] for c in lat)),
            "max_ms": float(max(c["latency_max_ms"] for c in lat)),
        }
    for kind in ("pick", "place"):
        cs = [s.correction for s in done if s.kind == kind]
        if not cs:
            continue
        out[kind] = {
            "corrections": len(cs),
            "mean_updates": float(np.mean([c["updates"] for c in cs])),
            "mean_correction_time_s": float(np.mean([c["time_s"] for c in cs])),
            "mean_correction_distance_mm": float(np.mean([c["distance_mm"] for c in cs])),
            "correction_timeouts": int(sum(c["status"] == "timeout" for c in cs)),
            "correction_settled": int(sum(c["status"] == "settled" for c in cs)),
            "reapproached": int(sum(bool(c.get("reapproach_moves")) for c in cs)),
        }
    return out


def uncertainty_stats(trials: list[TrialResult]) -> dict:
    """Per subtask: corrections flagged uncertain, and the flag against a failed subtask.

    ``confusion`` counts corrections by (flagged, failed): ``tp`` flagged and failed, ``fp``
    flagged and succeeded, ``fn`` not flagged and failed, ``tn`` neither. ``precision`` is the
    fraction of flagged corrections whose subtask failed, ``recall`` the fraction of failed
    subtasks that were flagged (None when undefined). ``held`` counts corrections ended as
    ``uncertain`` (on_uncertain "hold"). Only subtasks with a correction count."""
    out: dict = {}
    for kind in ("pick", "place", "all"):
        subs = [
            s
            for t in trials
            for tr in t.transfers
            for s in tr.subtasks
            if s.correction and kind in ("all", s.kind)
        ]
        flagged = [bool(s.correction.get("uncertain")) for s in subs]
        failed = [not s.success for s in subs]
        tp = sum(f and x for f, x in zip(flagged, failed, strict=True))
        fp = sum(f and not x for f, x in zip(flagged, failed, strict=True))
        fn = sum(not f and x for f, x in zip(flagged, failed, strict=True))
        tn = len(subs) - tp - fp - fn
        out[kind] = {
            "corrections": len(subs),
            "flagged": tp + fp,
            "failed": tp + fn,
            "held": sum(s.correction.get("status") == "uncertain" for s in subs),
            "confusion": {"tp": tp, "fp": fp, "fn": fn, "tn": tn},
            "precision": tp / (tp + fp) if tp + fp else None,
            "recall": tp / (tp + fn) if tp + fn else None,
        }
    return out


def write_json(summary: dict, path: str | Path) -> None:
    """Write an eval summary atomically (``deploy.core.conventions.write_json``)."""
    from deploy.core.conventions import write_json as _write

    _write(summary, path)
