"""Fit the IVS ensemble: ``fit(FitConfig(...))`` is the one entry point (the CLI builds the config).

Loss per member (paper): ``MSE(action) + mu * BCE(termination)``, where MSE is the mean squared
Euclidean error of the 2-D action (mm^2) and BCE the binary cross-entropy of the termination
logit against phi; ``mu`` (default 1.0) weighs the two. The members' losses are summed, so each
member's gradient is that of its own loss. All k members train at once in one batched network
(:mod:`train.model`), each on batches drawn from its own trajectories.

Everything is seeded: epoch ``e`` draws its batches, augmentation and dropout from generators
seeded with ``(seed, e)``, so a run resumed from its checkpoint continues exactly as if it had
never stopped. The run directory holds::

    config.json               the FitConfig
    split.json                validation and per-member training episodes (store indices), and
                              the bad episodes left out (``skip_bad_episodes``)
    checkpoint.safetensors    weights, optimizer state, epoch, history (atomic; resumable)
    val_sample.safetensors    a few validation crops, for the export parity check
    metrics.json              per-epoch training and validation metrics, and the final ones
    curves.png                training curves (drawn when a call ends)
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from deploy.policy.preprocess import PreprocessConfig
from train.checkpoint import atomic_write_text, load_checkpoint, read_meta, save_checkpoint
from train.curves import plot_curves
from train.dataset import AugmentConfig, Augmenter, DemoData, Split, load_demos, split_episodes
from train.device import (
    DEVICES,
    PRECISIONS,
    StepPrecision,
    keep_freed_memory,
    resolve_device,
    resolve_precision,
)
from train.labels import LAMBDA_MM, NU_MM
from train.metrics import evaluate
from train.model import SUBTASKS, Ensemble, ModelConfig

log = logging.getLogger(__name__)

__all__ = ["FitConfig", "FitResult", "Learner", "TrainTensors", "epoch_batches", "fit", "predict"]

CHECKPOINT = "checkpoint.safetensors"
VAL_SAMPLE = "val_sample.safetensors"
RUN_FORMAT = "ivs-run"
RUN_VERSION = 1
# Fields that do not change what is learned: a run may be resumed with other values.
# skip_bad_episodes too: what it changes is the set of episodes, checked against split.json.
_RUNTIME_FIELDS = {
    "data",
    "out",
    "threads",
    "device",
    "progress",
    "resume",
    "stop_after",
    "skip_bad_episodes",
}


@dataclass(frozen=True)
class FitConfig:
    """Everything that defines a training run."""

    data: str  # path of the demo store (read through collect.store.DemoReader)
    out: str  # run directory (created; an existing run there is resumed)
    model: ModelConfig = field(default_factory=ModelConfig)  # architecture, incl. k members
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)  # crop + colour crop
    augment: AugmentConfig = field(default_factory=AugmentConfig)  # photometric only
    epochs: int = 10  # passes over each member's training frames (6 vs 10: docs/WORLD.md)
    batch_size: int = 32  # frames per member per step
    lr: float = 1e-3  # AdamW peak learning rate (cosine decay to lr * lr_final)
    lr_final: float = 0.05  # final learning rate as a fraction of lr
    weight_decay: float = 1e-4  # AdamW decoupled weight decay
    mu: float = 1.0  # weight of the termination BCE against the action MSE
    seed: int = 0  # seeds the split, the initialisation, batches, augmentation, dropout
    val_fraction: float = 1 / 6  # trajectories per subtask held out from every member (30/180)
    member_fraction: float = 5 / 6  # fraction of the remaining trajectories each member draws
    lambda_mm: float = LAMBDA_MM  # action length (mm)
    nu_mm: float = NU_MM  # termination radius (mm)
    # Termination rule (metrics, exported default): the paper's 0.7 with 3 of 4 members. With
    # nu = 1.25 mm it transfers 99.6-100 % on development seeds; with the paper's nu = 2 mm the
    # same rule stops places too far off the peg (83-99 %; docs/WORLD.md).
    omega: float = 0.7  # member termination threshold
    kappa: int = 3  # members that must agree to terminate (capped at k)
    only_accepted: bool = True  # skip episodes the operator rejected
    skip_bad_episodes: bool = False  # leave out episodes the store's reader refuses, else stop
    max_steps_per_epoch: int | None = None  # cap on steps per epoch (tests, smoke runs)
    threads: int = 2  # torch intra-op threads (CPU)
    device: str = "auto"  # "auto" (CUDA if torch sees a GPU), "cpu" or "cuda"
    # "auto": fp32 on the CPU, mixed precision on CUDA (bf16, or fp16 with a gradient scaler);
    # weights, optimizer state and checkpoints are fp32 whatever runs the step.
    precision: str = "auto"
    progress: bool = True  # tqdm progress bars
    resume: bool = True  # continue an existing run in ``out`` (same config) instead of failing
    stop_after: int | None = None  # end this call after this many epochs (resume later)

    def __post_init__(self) -> None:
        if self.model.crop_size != self.preprocess.crop_size:
            raise ValueError(
                f"model.crop_size {self.model.crop_size} != preprocess.crop_size"
                f" {self.preprocess.crop_size}"
            )
        if self.epochs < 1 or self.batch_size < 1 or self.threads < 1:
            raise ValueError("epochs, batch_size and threads must be >= 1")
        if not (self.lr > 0 and 0 < self.lr_final <= 1 and self.mu >= 0):
            raise ValueError("need lr > 0, 0 < lr_final <= 1, mu >= 0")
        if not 0 < self.omega <= 1 or self.kappa < 1:
            raise ValueError("need 0 < omega <= 1 and kappa >= 1")
        if not (self.lambda_mm > 0 and self.nu_mm >= 0):
            raise ValueError(
                f"need lambda_mm > 0 and nu_mm >= 0, got {self.lambda_mm}, {self.nu_mm}"
            )
        if self.device not in DEVICES:
            raise ValueError(f"device must be one of {DEVICES}, got {self.device!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")

    @property
    def members(self) -> int:
        return self.model.members

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        d["preprocess"] = self.preprocess.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FitConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"FitConfig: unknown field(s) {unknown}")
        return cls(
            **{
                **d,
                "model": ModelConfig.from_dict(d["model"]),
                "preprocess": PreprocessConfig.from_dict(d["preprocess"]),
                "augment": AugmentConfig(**d["augment"]),
            }
        )


@dataclass
class FitResult:
    """What :func:`fit` returns."""

    run_dir: Path
    history: list[dict[str, Any]]  # one entry per epoch
    final: dict[str, Any]  # validation metrics of the final model
    wall_s: float  # time spent in this call (loading + training)
    train_s: float  # time spent in training epochs in this call
    complete: bool  # all cfg.epochs are done


def _result_fields(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if k not in _RUNTIME_FIELDS}


def _optim_state(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors = {}
    for pid, st in sd["state"].items():
        for key, v in st.items():
            tensors[f"optim.{pid}.{key}"] = (
                v.detach().cpu() if torch.is_tensor(v) else torch.tensor(v)
            )
    return tensors, {"param_groups": sd["param_groups"]}


def _load_optim_state(
    opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict[str, Any]
) -> None:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, v in tensors.items():
        if name.startswith("optim."):
            _, pid, key = name.split(".", 2)
            state.setdefault(int(pid), {})[key] = v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def epoch_batches(
    data: DemoData, split: Split, batch: int, rng: np.random.Generator, cap: int | None
) -> np.ndarray:
    """(steps, K, B) frame indices: every member walks a fresh permutation of its frames."""
    frames = [data.frames_of(m) for m in split.members]
    steps = math.ceil(max(len(f) for f in frames) / batch)
    if cap is not None:
        steps = min(steps, cap)
    need = steps * batch
    out = np.empty((len(frames), need), dtype=np.int64)
    for i, f in enumerate(frames):
        reps = math.ceil(need / len(f))
        out[i] = np.concatenate([rng.permutation(f) for _ in range(reps)])[:need]
    return out.reshape(len(frames), steps, batch).transpose(1, 0, 2)


@torch.inference_mode()
def predict(
    model: Ensemble, crops: np.ndarray, subtask: np.ndarray, batch: int = 128
) -> tuple[np.ndarray, np.ndarray]:
    """Inference path (fp32, on the model's device) over many crops: action (K, N, 2) and
    p_term (K, N) as numpy."""
    model.eval()
    dev = model.mean.device
    acts, probs = [], []
    for i in range(0, len(crops), batch):
        image = torch.from_numpy(crops[i : i + batch]).to(dev)
        a, p = model(image, torch.from_numpy(subtask[i : i + batch]).to(dev))
        acts.append(a.cpu().numpy())
        probs.append(p.cpu().numpy())
    if not acts:
        k = model.cfg.members
        return np.zeros((k, 0, 2), np.float32), np.zeros((k, 0), np.float32)
    return np.concatenate(acts, axis=1), np.concatenate(probs, axis=1)


def _validate(model: Ensemble, data: DemoData, val_frames: np.ndarray, cfg: FitConfig) -> dict:
    a, p = predict(model, data.crops[val_frames], data.subtask[val_frames])
    return evaluate(
        a,
        p,
        data.action[val_frames],
        data.term[val_frames],
        data.moving[val_frames],
        data.subtask[val_frames],
        cfg.omega,
        cfg.kappa,
        SUBTASKS,
    )


def _fit_normalisation(model: Ensemble, data: DemoData, frames: np.ndarray, seed: int) -> None:
    rng = np.random.default_rng([seed, 17])
    pick = rng.choice(frames, size=min(len(frames), 512), replace=False)
    px = data.crops[np.sort(pick)].reshape(-1, 3).astype(np.float64)
    model.set_normalisation(torch.from_numpy(px.mean(0)), torch.from_numpy(px.std(0)))


def _summary(history: list[dict[str, Any]]) -> str:
    h = history[-1]
    e = h["val"]["ensemble"]

    def f(v: Any, fmt: str) -> str:
        return "n/a" if v is None else format(v, fmt)

    return (
        f"epoch {h['epoch']}: train loss {np.mean(h['train_loss']):.4f} | val ensemble angle"
        f" {f(e['angle_mean_deg'], '.1f')} deg mean / {f(e['angle_median_deg'], '.1f')} median"
        f" ({f(e['angle_far_mean_deg'], '.1f')} / {f(e['angle_far_median_deg'], '.1f')} beyond nu),"
        f" term P {f(e['precision'], '.3f')} R {f(e['recall'], '.3f')} | {h['time_s']:.1f} s"
    )


def _write_outputs(
    run: Path, history: list[dict[str, Any]], extra: dict[str, Any], plot: bool
) -> None:
    doc = {"history": history, **extra}
    atomic_write_text(run / "metrics.json", json.dumps(doc, indent=1, sort_keys=True))
    if not plot:
        return
    try:
        plot_curves(history, run / "curves.png")
    except Exception:  # a plot must never kill a training run
        log.exception("could not draw the training curves")


class TrainTensors:
    """The training set as tensors on the training device (uint8 crops: 67.5 kB each)."""

    def __init__(self, data: DemoData, device: torch.device) -> None:
        self.crops = torch.from_numpy(data.crops).to(device)
        self.action = torch.from_numpy(data.action).to(device)
        self.term = torch.from_numpy(data.term).to(device)
        self.subtask = torch.from_numpy(data.subtask).to(device)
        self.device = device


@dataclass
class Learner:
    """What a training step updates and how it computes."""

    model: Ensemble
    opt: torch.optim.Optimizer
    scaler: torch.amp.GradScaler  # a pass-through unless the precision is fp16
    prec: StepPrecision
    data: TrainTensors

    def step(self, aug: Augmenter, idx_np: np.ndarray, mu: float) -> torch.Tensor:
        """One optimizer step on (K, B) frame indices; returns (3, K) loss, MSE, BCE."""
        t, prec = self.data, self.prec
        idx = torch.from_numpy(idx_np).to(t.device)
        dtype = prec.autocast_dtype or torch.float32  # autocast's rounding, done at the source
        x = aug.normalised(t.crops[idx], self.model.mean, self.model.std, dtype)
        with torch.autocast(
            t.device.type, dtype=prec.autocast_dtype, enabled=prec.autocast_dtype is not None
        ):
            a, logit = self.model.forward_members(x, t.subtask[idx], normalised=True)
        a, logit = a.float(), logit.float()
        mse = (a - t.action[idx]).pow(2).sum(-1).mean(1)
        bce = F.binary_cross_entropy_with_logits(logit, t.term[idx], reduction="none").mean(1)
        loss = mse + mu * bce
        self.opt.zero_grad(set_to_none=True)
        self.scaler.scale(loss.sum()).backward()
        self.scaler.step(self.opt)
        self.scaler.update()
        return torch.stack([loss, mse, bce]).detach().double()


def learning_rate(cfg: FitConfig, frac: float) -> float:
    """The schedule: cosine decay from ``cfg.lr`` to ``cfg.lr * cfg.lr_final`` as the fraction
    ``frac`` of all training steps done goes from 0 to 1."""
    return cfg.lr * (cfg.lr_final + (1 - cfg.lr_final) * 0.5 * (1 + math.cos(math.pi * frac)))


def _train_epoch(
    cfg: FitConfig,
    learner: Learner,
    aug: Augmenter,
    batches: np.ndarray,
    epoch: int,
    steps_per_epoch: int,
) -> tuple[torch.Tensor, float]:
    """One epoch of steps; returns the (3, K) sums of loss, MSE, BCE and the last lr."""
    learner.model.train()
    total_steps = cfg.epochs * steps_per_epoch
    sums = torch.zeros((3, cfg.members), dtype=torch.float64, device=learner.data.device)
    lr = cfg.lr
    bar = tqdm(
        batches, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="step", disable=not cfg.progress
    )
    for step, idx_np in enumerate(bar):
        lr = learning_rate(cfg, (epoch * steps_per_epoch + step) / max(1, total_steps))
        for g in learner.opt.param_groups:
            g["lr"] = lr
        losses = learner.step(aug, idx_np, cfg.mu)
        sums += losses
        if cfg.progress and step % 10 == 0:  # reading a loss waits for the device
            bar.set_postfix(loss=f"{float(losses[0].mean()):.3f}", lr=f"{lr:.1e}")
    return sums, lr


def fit(cfg: FitConfig) -> FitResult:
    """Train (or resume) the ensemble described by ``cfg``; see the module docstring."""
    t_start = time.perf_counter()
    run = Path(cfg.out)
    device = resolve_device(cfg.device)
    prec = resolve_precision(cfg.precision, device)
    log.info("training on %s (%s)", device, prec.name)
    run.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    ckpt_path = run / CHECKPOINT
    prior = read_meta(ckpt_path) if ckpt_path.exists() else None
    if prior is not None:
        if not cfg.resume:
            raise FileExistsError(f"{run} already holds a run; use another --out or resume")
        # Through from_dict: fields added since that run began compare at their defaults.
        theirs = _result_fields(FitConfig.from_dict(prior["config"]).to_dict())
        mine = _result_fields(cfg.to_dict())
        diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
        if diff:
            raise ValueError(f"{run} holds a run with a different config (fields {diff})")

    data = load_demos(
        cfg.data, cfg.preprocess, cfg.lambda_mm, cfg.nu_mm, cfg.only_accepted, cfg.progress,
        skip_bad=cfg.skip_bad_episodes,
    )  # fmt: skip
    if prior is not None and prior["data_fingerprint"] != data.fingerprint:
        raise ValueError(f"{run}: the demo store changed since this run began (fingerprint)")
    split = split_episodes(data, cfg.members, cfg.val_fraction, cfg.member_fraction, cfg.seed)
    val_frames = data.frames_of(split.val)
    pool = np.unique(np.concatenate([data.frames_of(m) for m in split.members]))
    store_ids = {
        "val": [data.episodes[i]["store_index"] for i in split.val],
        "members": [[data.episodes[i]["store_index"] for i in m] for m in split.members],
    }
    if data.bad_episodes:
        store_ids["bad_episodes"] = data.bad_episodes
    heads = head_coverage(data, split)
    if prior is not None and (run / "split.json").exists():
        before = json.loads((run / "split.json").read_text())
        if {k: before.get(k) for k in ("val", "members")} != {
            k: store_ids[k] for k in ("val", "members")
        }:
            raise ValueError(
                f"{run}: the usable episodes changed since this run began (split.json)"
            )
    if len(split.val) == 0:
        log.warning(
            "%s: no episode is held out for validation (%d usable episodes, val_fraction %.3g):"
            " no validation metrics, and export will refuse the run unless --allow-partial",
            cfg.data, len(data.episodes), cfg.val_fraction,
        )  # fmt: skip
    log.info(
        "split: %d val episodes (%d frames); members train on %s frames",
        len(split.val),
        len(val_frames),
        [len(data.frames_of(m)) for m in split.members],
    )

    torch.manual_seed(cfg.seed)
    model = Ensemble(cfg.model)
    _fit_normalisation(model, data, pool, cfg.seed)
    history: list[dict[str, Any]] = []
    start_epoch = 0
    prior_tensors: dict[str, torch.Tensor] = {}
    prior_meta: dict[str, Any] = {}
    if prior is not None:
        prior_tensors, prior_meta = load_checkpoint(ckpt_path)
        model.load_state_dict(
            {k[6:]: v for k, v in prior_tensors.items() if k.startswith("model.")}
        )
        history, start_epoch = prior_meta["history"], int(prior_meta["epoch"])
        log.info("resuming %s after epoch %d of %d", run, start_epoch, cfg.epochs)
    else:
        atomic_write_text(run / "config.json", json.dumps(cfg.to_dict(), indent=1))
        atomic_write_text(run / "split.json", json.dumps(store_ids, indent=1))
        _write_val_sample(run / VAL_SAMPLE, data, val_frames, cfg.seed)
    model.to(device)
    # fused: one kernel over all parameters instead of a dozen passes per step (same update).
    opt = torch.optim.AdamW(
        model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True
    )
    scaler = torch.amp.GradScaler(device.type, enabled=prec.grad_scaler)
    if prior is not None:
        _load_optim_state(opt, prior_tensors, prior_meta["optim"])
        if prec.grad_scaler and "grad_scaler" in prior_meta:
            scaler.load_state_dict(prior_meta["grad_scaler"])

    steps_per_epoch = epoch_batches(
        data, split, cfg.batch_size, np.random.default_rng(0), cfg.max_steps_per_epoch
    ).shape[0]
    learner = Learner(model, opt, scaler, prec, TrainTensors(data, device))
    train_s = 0.0
    end_epoch = cfg.epochs
    if cfg.stop_after is not None:
        end_epoch = min(end_epoch, start_epoch + cfg.stop_after)
    for epoch in range(start_epoch, end_epoch):
        t0, c0 = time.perf_counter(), time.process_time()
        rng = np.random.default_rng([cfg.seed, epoch])
        gen = torch.Generator(device).manual_seed(cfg.seed * 1_000_003 + epoch)
        torch.manual_seed(cfg.seed * 1_000_033 + epoch)  # dropout
        batches = epoch_batches(data, split, cfg.batch_size, rng, cfg.max_steps_per_epoch)
        aug = Augmenter(cfg.augment, cfg.preprocess.background, gen)
        cpu_memory = keep_freed_memory() if device.type == "cpu" else contextlib.nullcontext()
        with cpu_memory:
            sums, lr = _train_epoch(cfg, learner, aug, batches, epoch, steps_per_epoch)
            val = _validate(model, data, val_frames, cfg)
        n = len(batches)
        dt = time.perf_counter() - t0
        train_s += dt
        mean_losses = (sums / n).cpu().numpy()
        history.append(
            {
                "epoch": epoch + 1,
                "steps": n,
                "lr": lr,
                "train_loss": mean_losses[0].tolist(),
                "train_mse": mean_losses[1].tolist(),
                "train_bce": mean_losses[2].tolist(),
                "val": val,
                "time_s": dt,
                "cpu_s": time.process_time() - c0,  # all threads; wall time suffers from load
                "loadavg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
                "device": device.type,
                "precision": prec.name,
            }
        )
        tensors = {f"model.{k}": v.detach().cpu() for k, v in model.state_dict().items()}
        opt_tensors, opt_meta = _optim_state(opt)
        meta = {
            "format": RUN_FORMAT,
            "version": RUN_VERSION,
            "config": cfg.to_dict(),
            "model": cfg.model.to_dict(),
            "epoch": epoch + 1,
            "history": history,
            "optim": opt_meta,
            "data_fingerprint": data.fingerprint,
            "split": store_ids,
            "heads": heads,
        }
        if prec.grad_scaler:
            meta["grad_scaler"] = scaler.state_dict()
        save_checkpoint(ckpt_path, {**tensors, **opt_tensors}, meta)
        _write_outputs(run, history, {"complete": epoch + 1 == cfg.epochs}, plot=False)
        log.info("%s", _summary(history))

    final = history[-1]["val"] if history else {}
    wall = time.perf_counter() - t_start
    complete = len(history) >= cfg.epochs
    _write_outputs(
        run,
        history,
        {
            "complete": complete,
            "final": final,
            "train_s_total": sum(h["time_s"] for h in history),
            "train_cpu_s_total": sum(h.get("cpu_s", 0.0) for h in history),
            "frames": {"train_pool": int(len(pool)), "val": int(len(val_frames))},
        },
        plot=True,
    )
    log.info(
        "run %s %s: %.1f s in this call (%.1f s training)",
        run,
        "complete" if complete else f"stopped after epoch {len(history)}",
        wall,
        train_s,
    )
    return FitResult(run, history, final, wall, train_s, complete)


def head_coverage(data: DemoData, split: Split) -> dict[str, dict[str, Any]]:
    """Per subtask: the training frames of that subtask each member sees and the held-out
    episodes of it. A head with 0 frames in some member never trained there; one with 0
    held-out episodes was never validated. The export refuses both unless told."""
    out = {}
    for s, name in enumerate(SUBTASKS):
        out[name] = {
            "train_frames": [
                int(np.count_nonzero(data.subtask[data.frames_of(m)] == s)) for m in split.members
            ],
            "val_episodes": sum(1 for i in split.val if data.episodes[i]["subtask"] == name),
        }
    return out


def _write_val_sample(path: Path, data: DemoData, val_frames: np.ndarray, seed: int) -> None:
    """Up to 64 validation crops (both subtasks) for the export's parity check."""
    rng = np.random.default_rng([seed, 23])
    frames = val_frames if len(val_frames) else np.arange(min(len(data), 64))
    pick = np.sort(rng.choice(frames, size=min(64, len(frames)), replace=False))
    tensors = {
        "image": torch.from_numpy(data.crops[pick].copy()),
        "subtask": torch.from_numpy(data.subtask[pick].copy()),
    }
    save_checkpoint(path, tensors, {"frames": pick.tolist()})


def load_run(run_dir: str | Path) -> tuple[Ensemble, FitConfig, dict[str, Any]]:
    """The trained model (eval mode), its config and the checkpoint metadata of a run."""
    tensors, meta = load_checkpoint(Path(run_dir) / CHECKPOINT)
    if meta.get("format") != RUN_FORMAT:
        raise ValueError(f"{run_dir}: not an IVS run checkpoint")
    cfg = FitConfig.from_dict(meta["config"])
    model = Ensemble(ModelConfig.from_dict(meta["model"]))
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    return model.eval(), cfg, meta


def with_members(cfg: FitConfig, members: int) -> FitConfig:
    """``cfg`` with another ensemble size."""
    return replace(cfg, model=replace(cfg.model, members=members))
