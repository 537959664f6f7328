"""``ivs-train``: a thin command line over ``train.fit.fit`` and ``train.export.export``.

  ivs-train fit --data STORE --out RUN_DIR [--ensemble K --epochs E --seed S --device D ...]
  ivs-train export --run RUN_DIR --out MODEL.onnx [--omega W --kappa K]
  ivs-train calibrate --data CAL.npz --out CAL.onnx

Options follow the convention of all four tools (docs/CLI.md).
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from deploy.core import conventions as cc
from deploy.policy.preprocess import PreprocessConfig
from train.dataset import AugmentConfig
from train.device import DEVICES, PRECISIONS
from train.model import ModelConfig

if TYPE_CHECKING:
    from train.fit import FitConfig

log = logging.getLogger(__name__)
PROG = "ivs-train"

__all__ = ["build_fit_config", "main"]


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from e


def _parser() -> argparse.ArgumentParser:
    p = cc.parser(PROG, __doc__)
    sub = cc.subparsers(p)

    from train.fit import FitConfig  # noqa: F811  (the flags' defaults are the config's own)

    # The flags' defaults are the configs' own, so that --help shows what a run uses.
    d_model, d_fit, d_pre = ModelConfig(), FitConfig(data="", out=""), PreprocessConfig()
    f = sub.add_parser("fit", help="train (or resume) an ensemble on a demo store")
    f.set_defaults(resumable=True)  # Ctrl-C says: rerun to resume (the last finished epoch)
    f.add_argument("--data", required=True, help="demo store directory")
    f.add_argument("--out", required=True, help="run directory (resumed if it holds this run)")
    f.add_argument("--ensemble", type=int, default=d_model.members, help="members k")
    f.add_argument("--epochs", type=int, default=d_fit.epochs, help="epochs")
    f.add_argument("--seed", type=int, default=0, help="seed of the members' splits and weights")
    f.add_argument(
        "--batch-size", type=int, default=d_fit.batch_size, help="frames per member per step"
    )
    f.add_argument("--lr", type=float, default=d_fit.lr, help="peak learning rate (AdamW)")
    f.add_argument("--mu", type=float, default=d_fit.mu, help="termination loss weight")
    f.add_argument(
        "--nu", type=float, default=d_fit.nu_mm, metavar="MM", help="termination label radius"
    )
    f.add_argument(
        "--lambda",
        dest="lambda_mm",
        type=float,
        default=d_fit.lambda_mm,
        metavar="MM",
        help="action label length",
    )
    f.add_argument("--threads", type=int, default=d_fit.threads, help="torch threads (CPU)")
    f.add_argument(
        "--device",
        choices=DEVICES,
        default="auto",
        help="where to train: auto = CUDA when torch sees a GPU, else the CPU",
    )
    f.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="auto",
        help="step precision: auto = bf16 on a CPU with AMX tiles, else fp32 on the CPU; bf16 (or "
        "fp16 + gradient scaling) on CUDA",
    )
    f.add_argument(
        "--channels", type=_ints, default=",".join(map(str, d_model.channels)),
        help="conv channels, comma-separated",
    )  # fmt: skip
    f.add_argument("--hidden", type=int, default=d_model.hidden, help="dense head width")
    f.add_argument("--dropout", type=float, default=d_model.dropout, help="dense dropout")
    f.add_argument(
        "--first-stride", type=int, default=d_model.first_stride, help="stride of the first conv"
    )
    f.add_argument(
        "--val-fraction", type=float, default=d_fit.val_fraction,
        help="trajectories held out for validation",
    )  # fmt: skip
    f.add_argument(
        "--member-fraction", type=float, default=d_fit.member_fraction,
        help="trajectories each member trains on",
    )  # fmt: skip
    f.add_argument(
        "--max-steps", type=int, default=None, help="cap steps per epoch (smoke runs; unset: none)"
    )
    f.add_argument(
        "--crop-size", type=int, default=d_pre.crop_size, help="preprocessing crop side (px)"
    )
    f.add_argument(
        "--radius-px", type=float, default=d_pre.radius_px, help="colour-crop radius (px)"
    )
    f.add_argument("--no-augment", action="store_true", help="disable photometric augmentation")
    cc.add_no_progress(f)
    cc.add_json(f, "the run summary")
    f.add_argument("--fresh", action="store_true", help="fail instead of resuming a run in --out")
    f.add_argument(
        "--stop-after", type=int, default=None,
        help="end after N epochs (resumable; unset: run them all)",
    )  # fmt: skip
    f.add_argument(
        "--skip-bad-episodes",
        action="store_true",
        help="leave out episodes the store's reader refuses (default: stop, naming the episode)",
    )

    e = sub.add_parser("export", help="export a run to one ONNX file (with parity checks)")
    e.add_argument("--run", required=True, help="run directory written by `ivs-train fit`")
    e.add_argument("--out", required=True, help="output .onnx path")
    e.add_argument(
        "--reference-frames",
        type=int,
        default=1,
        help="crops to run through onnx.reference (0 = skip; slow on full-size models)",
    )
    e.add_argument(
        "--omega", type=float, default=None,
        help=f"the model's termination threshold (unset: the run's, {d_fit.omega:g} unless it "
        "was fitted with another)",
    )  # fmt: skip
    e.add_argument(
        "--kappa", type=int, default=None,
        help=f"the model's members that must agree, at most the run's k (unset: the run's, "
        f"{d_fit.kappa} capped at k)",
    )  # fmt: skip
    e.add_argument(
        "--uncertainty-quantile",
        type=float,
        default=0.99,
        help="quantile of the held-out scores the safety signal's thresholds are set at",
    )
    e.add_argument(
        "--no-uncertainty",
        action="store_true",
        help="write no uncertainty block (the export then needs no demo store)",
    )
    e.add_argument(
        "--allow-partial",
        action="store_true",
        help="export an unfinished run, or one with an untrained or unvalidated head (recorded"
        " in the model's metadata; deploy refuses to run an untrained head)",
    )
    cc.add_no_progress(e)
    cc.add_json(e, "the export report")

    c = sub.add_parser("calibrate", help="fit the CAL baseline's tip model and export it")
    c.add_argument("--data", required=True, help=".npz from `ivs-collect fiducial`")
    c.add_argument("--out", required=True, help="output .onnx path")
    c.add_argument("--window", type=int, default=4, help="commands in the LSTM's history")
    c.add_argument("--members", type=int, default=3, help="ensemble size (median)")
    c.add_argument("--steps", type=int, default=1500, help="optimiser steps per member")
    c.add_argument("--seed", type=int, default=0, help="seed of the members")
    cc.add_no_progress(c)
    cc.add_json(c, "the calibration report")
    return p


def build_fit_config(a: argparse.Namespace) -> FitConfig:
    """The FitConfig for parsed ``fit`` arguments (unset options keep the config defaults)."""
    from train.fit import FitConfig  # noqa: F811  (runtime import; torch loads lazily)

    def pick(**kw: object) -> dict[str, object]:
        return {k: v for k, v in kw.items() if v is not None}

    pre = replace(PreprocessConfig(), **pick(crop_size=a.crop_size, radius_px=a.radius_px))
    model = replace(
        ModelConfig(),
        members=a.ensemble,
        crop_size=pre.crop_size,
        **pick(
            channels=a.channels, hidden=a.hidden, dropout=a.dropout, first_stride=a.first_stride
        ),
    )
    return FitConfig(
        data=a.data,
        out=a.out,
        model=model,
        preprocess=pre,
        augment=AugmentConfig(enabled=not a.no_augment),
        seed=a.seed,
        progress=not a.no_progress,
        resume=not a.fresh,
        skip_bad_episodes=a.skip_bad_episodes,
        device=a.device,
        precision=a.precision,
        **pick(
            epochs=a.epochs,
            batch_size=a.batch_size,
            lr=a.lr,
            mu=a.mu,
            nu_mm=a.nu,
            lambda_mm=a.lambda_mm,
            threads=a.threads,
            val_fraction=a.val_fraction,
            member_fraction=a.member_fraction,
            max_steps_per_epoch=a.max_steps,
            stop_after=a.stop_after,
        ),
    )


def cmd_fit(a: argparse.Namespace) -> int:
    from train.fit import fit

    cfg = cc.usage_error(lambda: build_fit_config(a))
    if not Path(a.data).is_dir():  # before --out is made: a typo leaves nothing behind
        raise FileNotFoundError(f"--data {a.data}: no such demo store (a folder)")
    cc.check_out_dir(a.out, "--out", ours=("config.json", "checkpoint.safetensors"), what="a run")
    res = fit(cfg)
    ens = res.final.get("ensemble", {})
    out = {
        "run": str(res.run_dir),
        "wall_s": round(res.wall_s, 1),
        "train_s": round(res.train_s, 1),
        "complete": res.complete,
        "val_ensemble": {
            k: ens.get(k) for k in ("angle_mean_deg", "angle_median_deg", "precision", "recall")
        },
    }
    rows = [(k, v) for k, v in out.items() if k != "val_ensemble"]
    rows += [(f"validation {k}", _num(v)) for k, v in out["val_ensemble"].items()]
    cc.emit(out, a.json, cc.table(rows))
    return 0


def cmd_export(a: argparse.Namespace) -> int:
    from train.export import export

    if not 0.0 < a.uncertainty_quantile < 1.0:
        raise cc.UsageError(
            f"--uncertainty-quantile must be in (0, 1), got {a.uncertainty_quantile}"
        )
    cc.check_out(a.out, "--out")
    cc.check_out(a.json, "--json")
    rep = export(
        a.run,
        a.out,
        reference_frames=a.reference_frames,
        omega=a.omega,
        kappa=a.kappa,
        uncertainty_quantile=None if a.no_uncertainty else a.uncertainty_quantile,
        allow_partial=a.allow_partial,
        progress=not a.no_progress,
    )
    out = {
        "out": str(rep.path),
        "members": rep.members,
        "ort_max_abs": rep.ort_max_abs,
        "reference_max_abs": rep.reference_max_abs,
        "parity_frames": rep.parity_frames,
        "size_bytes": rep.size_bytes,
    }
    out.update(_redraw_curves(Path(a.run), rep.path))
    cc.emit(out, a.json, cc.table([(k, _num(v)) for k, v in out.items()]))
    return 0


def _redraw_curves(run: Path, model: Path) -> dict[str, object]:
    """Redraw the run's curves.png naming the omega / kappa the exported model carries."""
    import json

    from deploy.policy.onnx_policy import OnnxEnsemble
    from train.curves import plot_curves

    pol = OnnxEnsemble(model, warmup=0)
    metrics = run / "metrics.json"
    if metrics.exists():
        plot_curves(json.loads(metrics.read_text()).get("history", []), run / "curves.png",
                    exported=(pol.omega, pol.kappa))  # fmt: skip
    return {"omega": pol.omega, "kappa": pol.kappa}


def cmd_calibrate(a: argparse.Namespace) -> int:
    from train.calibration import CalFitConfig, fit_calibration

    cc.check_out(a.out, "--out")
    cc.check_out(a.json, "--json")
    cfg = CalFitConfig(
        data=a.data, out=a.out, window=a.window, members=a.members, steps=a.steps, seed=a.seed
    )
    out = fit_calibration(cfg, progress=not a.no_progress)
    flat = [(k, _num(v)) for k, v in out.items() if not isinstance(v, dict)]
    cc.emit(out, a.json, cc.table(flat))
    return 0


def _num(v: object) -> object:
    return f"{v:.4g}" if isinstance(v, float) else v


_COMMANDS = {"fit": cmd_fit, "export": cmd_export, "calibrate": cmd_calibrate}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ivs-train`` console script."""
    return cc.run(PROG, _parser, argv, lambda a: _COMMANDS[a.cmd](a))


if __name__ == "__main__":
    sys.exit(main())
