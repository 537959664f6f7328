"""Export a trained run to one self-describing ONNX file (see docs/CONTRACTS.md).

Graph: ``image`` uint8 (N, S, S, 3) NHWC preprocessed crops and ``subtask`` int64 (N,) in;
``action`` float32 (K, N, 2) and ``p_term`` float32 (K, N) out, every member batched in one
graph. ``metadata_props["ivs"]`` holds a JSON document with the preprocessing parameters,
lambda, nu, omega, kappa, subtask names, member count, data fingerprint and git revision, so
deploy needs nothing from train.

Checks before the file is (atomically) written: onnxruntime against torch on the run's
validation crops (max abs difference <= 1e-4), and the graph run once through onnx's reference
evaluator as an independent implementation.

Unfinished runs are refused: a run stopped before its last epoch (``--stop-after``, Ctrl-C, a
killed trainer), a run with a head that never saw a training frame in some member (a picks-only
store leaves the place head at its initial weights) and a run with no held-out episodes of a
subtask (never validated) raise `PartialRunError` naming each reason. ``allow_partial=True``
(``--allow-partial``) exports it anyway and records the reasons in the metadata
(``train.partial``) and the untrained subtasks in ``untrained_heads``, which deploy refuses to
run.
"""

from __future__ import annotations

import io
import json
import logging
import subprocess
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch
from safetensors.torch import load_file

from deploy.core.files import read_regular_text
from deploy.policy.onnx_policy import (
    ACTION_OUTPUT,
    FORMAT,
    FORMAT_VERSION,
    IMAGE_INPUT,
    METADATA_KEY,
    P_TERM_OUTPUT,
    SUBTASK_INPUT,
)
from deploy.policy.uncertainty import crop_features
from train.checkpoint import atomic_write_bytes
from train.dataset import load_demos
from train.fit import VAL_SAMPLE, load_run, predict
from train.metrics import fit_uncertainty
from train.model import SUBTASKS, Ensemble

log = logging.getLogger(__name__)

__all__ = ["ExportError", "ExportReport", "export", "export_model", "ivs_metadata"]

OPSET = 17
RATE_HZ = 10.0
PARITY_TOL = 1e-4
UNCERTAINTY_QUANTILE = 0.99  # the safety signal flags about 1 % of held-out frames
P_TERM_GATE = 0.5  # disagreement counts only while the mean p_term is below this


class ExportError(RuntimeError):
    """The exported graph does not reproduce the torch model, or the run cannot be exported."""


class PartialRunError(ExportError):
    """The run is unfinished, has an untrained head or was never validated (see
    `partial_reasons`); ``--allow-partial`` exports it anyway."""


def run_heads(meta: dict[str, Any]) -> dict[str, dict[str, Any]] | None:
    """The checkpoint's record of each head's training frames and held-out episodes."""
    heads = meta.get("heads")
    return heads if isinstance(heads, dict) else None


def partial_reasons(cfg: Any, meta: dict[str, Any]) -> tuple[list[str], list[str]]:
    """(why the run is not a finished, fully trained, validated run; the untrained heads)."""
    reasons, untrained = [], []
    done = int(meta.get("epoch", 0))
    if done < cfg.epochs:
        reasons.append(
            f"the run is unfinished: {done} of {cfg.epochs} epochs done (resume it with"
            " `ivs-train fit` and the same --out)"
        )
    heads = run_heads(meta)
    if heads is None:
        reasons.append("the run does not record which heads trained (an older ivs-train)")
        return reasons, untrained
    for name in SUBTASKS:
        h = heads.get(name, {})
        frames = h.get("train_frames") or [0]
        if min(frames) == 0:
            untrained.append(name)
            idle = sum(1 for f in frames if f == 0)
            reasons.append(
                f"the {name} head never trained ({idle} of {len(frames)} member(s) saw no"
                f" {name} frame)"
            )
        elif not h.get("val_episodes"):
            reasons.append(f"the {name} head was never validated (no held-out {name} episodes)")
    return reasons, untrained


@dataclass
class ExportReport:
    """What :func:`export` checked and wrote."""

    path: Path
    members: int
    ort_max_abs: float  # onnxruntime vs torch on the validation crops
    reference_max_abs: float | None  # onnx.reference vs torch (None if skipped)
    parity_frames: int
    metadata: dict[str, Any]
    size_bytes: int


def git_revision(repo: Path | None = None) -> str:
    """``git rev-parse HEAD`` of the source tree (with ``-dirty`` if tracked files changed)."""
    repo = repo or Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, timeout=10
        )
        if rev.returncode != 0:
            return "unknown"
        dirty = subprocess.run(
            ["git", "diff", "--quiet", "HEAD", "--"], cwd=repo, capture_output=True, timeout=10
        )
        return rev.stdout.strip() + ("-dirty" if dirty.returncode == 1 else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def ivs_metadata(
    members: int,
    crop_size: int,
    preprocess: dict[str, Any],
    lambda_mm: float,
    nu_mm: float,
    omega: float,
    kappa: int,
    data_fingerprint: str,
    train: dict[str, Any],
) -> dict[str, Any]:
    """The ``metadata_props["ivs"]`` document (docs/CONTRACTS.md, "ONNX ensemble")."""
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "input": {
            "name": IMAGE_INPUT,
            "height": crop_size,
            "width": crop_size,
            "channels": 3,
            "dtype": "uint8",
            "layout": "NHWC",
        },
        "outputs": {
            ACTION_OUTPUT: "float32 (K, N, 2) mm, robot base frame, length ~ lambda",
            P_TERM_OUTPUT: "float32 (K, N) termination probability per member",
        },
        "subtask_input": f"{SUBTASK_INPUT} int64 (N,): index into subtasks",
        "subtasks": list(SUBTASKS),
        "members": members,
        "preprocess": preprocess,
        "lambda_mm": lambda_mm,
        "nu_mm": nu_mm,
        "omega": omega,
        "kappa": min(kappa, members),
        "rate_hz": RATE_HZ,
        "data_fingerprint": data_fingerprint,
        "git_rev": git_revision(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "train": train,
    }


def export_model(model: Ensemble, metadata: dict[str, Any] | None = None) -> onnx.ModelProto:
    """Trace ``model`` (eval mode) into an ONNX model with dynamic batch size."""
    model = model.eval()
    s = model.cfg.crop_size
    image = torch.zeros((1, s, s, 3), dtype=torch.uint8)
    subtask = torch.zeros((1,), dtype=torch.int64)
    buf = io.BytesIO()
    # The legacy TorchScript exporter (dynamo=False): the torch.export one specialises the batch
    # dimension of this model when traced with N = 1 and takes seconds longer. It warns that it
    # is deprecated; that is known and not the user's concern.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            model,
            (image, subtask),
            buf,
            input_names=[IMAGE_INPUT, SUBTASK_INPUT],
            output_names=[ACTION_OUTPUT, P_TERM_OUTPUT],
            dynamic_axes={
                IMAGE_INPUT: {0: "N"},
                SUBTASK_INPUT: {0: "N"},
                ACTION_OUTPUT: {1: "N"},
                P_TERM_OUTPUT: {1: "N"},
            },
            opset_version=OPSET,
            do_constant_folding=True,
            dynamo=False,
        )
    proto = onnx.load_from_string(buf.getvalue())
    proto.producer_name = "ivs-train"
    proto.doc_string = "IVS ensemble: uint8 NHWC crops + subtask -> per-member action, p_term"
    if metadata is not None:
        entry = proto.metadata_props.add()
        entry.key, entry.value = METADATA_KEY, json.dumps(metadata, sort_keys=True)
    onnx.checker.check_model(proto)
    return proto


def _torch_outputs(model: Ensemble, image: np.ndarray, subtask: np.ndarray) -> list[np.ndarray]:
    with torch.no_grad():
        a, p = model(torch.from_numpy(image), torch.from_numpy(subtask))
    return [a.numpy(), p.numpy()]


def _max_abs(a: list[np.ndarray], b: list[np.ndarray]) -> float:
    return max(float(np.max(np.abs(x - y))) if x.size else 0.0 for x, y in zip(a, b, strict=True))


def check_parity(
    proto: onnx.ModelProto,
    model: Ensemble,
    image: np.ndarray,
    subtask: np.ndarray,
    reference_frames: int = 1,
) -> tuple[float, float | None]:
    """Max abs differences: onnxruntime vs torch on all crops, onnx.reference on a few."""
    data = proto.SerializeToString()
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    got = sess.run([ACTION_OUTPUT, P_TERM_OUTPUT], {IMAGE_INPUT: image, SUBTASK_INPUT: subtask})
    ort_err = _max_abs(got, _torch_outputs(model, image, subtask))
    ref_err = None
    if reference_frames > 0:
        from onnx.reference import ReferenceEvaluator

        n = min(reference_frames, len(image))
        t0 = time.perf_counter()
        ref = ReferenceEvaluator(proto).run(
            None, {IMAGE_INPUT: image[:n], SUBTASK_INPUT: subtask[:n]}
        )
        ref_err = _max_abs(
            [np.asarray(r) for r in ref], _torch_outputs(model, image[:n], subtask[:n])
        )
        log.info("onnx reference evaluator: %d crop(s) in %.1f s", n, time.perf_counter() - t0)
    return ort_err, ref_err


def export(
    run_dir: str | Path,
    out: str | Path,
    reference_frames: int = 1,
    tol: float = PARITY_TOL,
    omega: float | None = None,
    kappa: int | None = None,
    uncertainty_quantile: float | None = UNCERTAINTY_QUANTILE,
    allow_partial: bool = False,
    progress: bool = False,
) -> ExportReport:
    """Export the run in ``run_dir`` to ``out`` (ONNX), after the parity checks.

    ``omega`` / ``kappa`` override the run's termination rule written as the model's defaults
    (deploy may still override them); None keeps the run's (the paper's 0.7 and 3).
    ``uncertainty_quantile`` fits the safety signal's thresholds at that quantile on the run's
    held-out episodes (it reads the run's demo store again); None writes no ``uncertainty``.
    A partial run (see the module docstring) raises `PartialRunError` unless ``allow_partial``.
    ``progress`` shows a bar while the demo store is read again (a minute for 360 demonstrations).
    """
    if uncertainty_quantile is not None and not 0.0 < uncertainty_quantile < 1.0:
        raise ValueError(f"uncertainty_quantile must be in (0, 1), got {uncertainty_quantile}")
    if omega is not None and not 0.0 < omega <= 1.0:
        raise ValueError(f"omega must be in (0, 1], got {omega}")
    if kappa is not None and kappa < 1:
        raise ValueError(f"kappa must be >= 1, got {kappa}")
    run_dir, out = Path(run_dir), Path(out)
    model, cfg, meta = load_run(run_dir)
    reasons, untrained = partial_reasons(cfg, meta)
    if reasons and not allow_partial:
        raise PartialRunError(
            f"{run_dir}: refusing to export: {'; '.join(reasons)}. Pass --allow-partial to"
            " export it anyway (recorded in the model's metadata; deploy refuses untrained heads)"
        )
    if kappa is not None and int(kappa) > cfg.members:
        raise ValueError(
            f"--kappa {kappa}: more members must agree than {run_dir} has ({cfg.members})"
        )
    for why in reasons:
        log.warning("%s: exporting a partial run (--allow-partial): %s", run_dir, why)
    last = meta["history"][-1] if meta.get("history") else {}
    ens = last.get("val", {}).get("ensemble", {})
    train_info = {
        "epochs_done": meta["epoch"],
        "epochs": cfg.epochs,
        "partial": reasons,
        "config": {k: v for k, v in meta["config"].items() if k not in ("data", "out")},
        "model": meta["model"],
        "val_ensemble": {
            k: ens.get(k) for k in ("angle_mean_deg", "angle_median_deg", "precision", "recall")
        },
        "data_path": meta["config"]["data"],
    }
    md = ivs_metadata(
        members=cfg.members,
        crop_size=cfg.preprocess.crop_size,
        preprocess=cfg.preprocess.to_dict(),
        lambda_mm=cfg.lambda_mm,
        nu_mm=cfg.nu_mm,
        omega=cfg.omega if omega is None else float(omega),
        kappa=cfg.kappa if kappa is None else int(kappa),
        data_fingerprint=meta["data_fingerprint"],
        train=train_info,
    )
    md["untrained_heads"] = untrained
    if uncertainty_quantile is not None and untrained:
        log.warning("%s: no uncertainty block: the %s head never trained", run_dir, untrained)
    elif uncertainty_quantile is not None:
        md["uncertainty"] = fit_run_uncertainty(
            run_dir, model, cfg, meta, uncertainty_quantile, progress=progress
        )
    proto = export_model(model, md)
    sample = load_file(str(run_dir / VAL_SAMPLE))
    image, subtask = sample["image"].numpy(), sample["subtask"].numpy()
    ort_err, ref_err = check_parity(proto, model, image, subtask, reference_frames)
    log.info("parity on %d crops: onnxruntime %.2e, reference %s", len(image), ort_err, ref_err)
    if not ort_err <= tol:
        raise ExportError(f"onnxruntime differs from torch by {ort_err:.2e} > {tol:.0e}")
    if ref_err is not None and not ref_err <= tol:
        raise ExportError(f"onnx reference evaluator differs from torch by {ref_err:.2e}")
    data = proto.SerializeToString()
    atomic_write_bytes(out, data)
    log.info("wrote %s (%d members, %.1f MB)", out, cfg.members, len(data) / 1e6)
    return ExportReport(out, cfg.members, ort_err, ref_err, len(image), md, len(data))


def fit_run_uncertainty(
    run_dir: Path,
    model: Ensemble,
    cfg: Any,
    meta: dict[str, Any],
    quantile: float,
    progress: bool = False,
) -> dict[str, Any]:
    """The ``uncertainty`` metadata block (docs/CONTRACTS.md) fitted on the run's split: the
    held-out episodes of ``split.json`` for the thresholds, the members' episodes for the
    crop-feature distribution. Reads the run's demo store and checks its fingerprint."""
    split_path = run_dir / "split.json"
    if not split_path.exists():
        raise ExportError(f"{run_dir}: no split.json to fit the uncertainty thresholds on")
    split = json.loads(read_regular_text(split_path, what="run split"))
    data = load_demos(
        meta["config"]["data"], cfg.preprocess, cfg.lambda_mm, cfg.nu_mm, cfg.only_accepted,
        progress=progress, skip_bad=cfg.skip_bad_episodes,
    )  # fmt: skip
    if data.fingerprint != meta["data_fingerprint"]:
        raise ExportError(
            f"{run_dir}: the demo store {meta['config']['data']} changed since training "
            "(fingerprint); cannot fit the uncertainty thresholds on its held-out episodes"
        )
    pos = {e["store_index"]: i for i, e in enumerate(data.episodes)}
    val_eps = np.array([pos[i] for i in split["val"]], dtype=np.int64)
    train_eps = np.array(sorted({pos[i] for m in split["members"] for i in m}), dtype=np.int64)
    val, train = data.frames_of(val_eps), data.frames_of(train_eps)
    if not len(val):
        raise ExportError(f"{run_dir}: the run has no held-out frames to fit uncertainty on")
    bg = cfg.preprocess.background
    feats = np.array([crop_features(c, bg) for c in data.crops])
    action, p_term = predict(model, data.crops[val], data.subtask[val])
    per = fit_uncertainty(
        action, p_term, data.term[val], data.subtask[val], feats[val], feats[train],
        data.subtask[train], cfg.lambda_mm, quantile, P_TERM_GATE, SUBTASKS,
    )  # fmt: skip
    for name, d in per.items():
        log.info(
            "uncertainty %s: disagreement > %.3f flags %.1f %% of held-out non-terminal frames, "
            "ood > %.2f flags %.1f %%",
            name,
            d["disagreement_threshold"],
            100 * d["fit"]["disagreement_flagged_fraction"],
            d["ood_threshold"],
            100 * d["fit"]["ood_flagged_fraction"],
        )
    return {
        "version": 1,
        "scores": {
            "disagreement": "mean |a_i - mean a| / lambda + (1 - mean resultant length), "
            "k member actions; counted while mean p_term < p_term_gate",
            "ood": "Mahalanobis distance of crop features (per-channel mean, std of the "
            "non-background pixels on 0..1, non-background fraction) from the training crops",
        },
        "quantile": quantile,
        "p_term_gate": P_TERM_GATE,
        "members": int(action.shape[0]),
        "background": list(bg),
        "fitted_on": {
            "disagreement": "held-out (split.json val) episodes, frames with phi = 0",
            "ood_distribution": "member training episodes",
            "ood_threshold": "held-out (split.json val) episodes, all frames",
            "val_episodes": len(val_eps),
            "data_fingerprint": data.fingerprint,
        },
        "subtasks": per,
    }
