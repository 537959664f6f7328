"""Training-step throughput on this machine: the current step, in fp32 and in bf16, against the
reference step (the step as first written), next to the machine's fp32 GEMM peak measured in the
same run.

All three steps train the default ensemble (k members, B crops per member per step) on the same
crops with the same weights:

* reference: augmentation as a chain of broadcast operations with fresh Gaussian noise for
  every pixel, the k member images copied into one channel stack for a ``groups=k`` first
  convolution, AdamW in its default (foreach) form, glibc's default malloc;
* current: ``train.fit.Learner`` in fp32, what ``ivs-train fit`` runs on a CPU without AMX tiles
  (docs/TRAINING.md says why it is faster);
* bf16: the same Learner under bf16 autocast, what ``fit --precision auto`` runs on a CPU with
  AMX tiles.

Achieved GFLOP/s = FLOPs of one step (forward + backward, counted by torch's FlopCounterMode:
the convolutions and matrix products of one member, times k) / seconds per step; the fraction is of the GEMM peak (best
of several n = 2048 fp32 matrix products on the same threads). The steps alternate round by
round, so other load on the machine hits them alike; the median over rounds is reported.

With ``--fit STORE`` it also trains each step for ``--fit-epochs`` on that demo store (same
split, batches, schedule, seed) and reports the held-out metrics of each, as ``fit`` does.

    python scripts/bench_train.py [--threads 2] [--rounds 5] [--steps 4] [--json PATH]
    python scripts/bench_train.py --fit out/reproduce/demos_A --fit-epochs 2 --json PATH
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from deploy.policy.preprocess import PreprocessConfig  # noqa: E402
from train.dataset import AugmentConfig, Augmenter, DemoData, load_demos, split_episodes  # noqa: E402
from train.device import keep_freed_memory, resolve_precision  # noqa: E402
from train.fit import (  # noqa: E402
    FitConfig,
    Learner,
    TrainTensors,
    epoch_batches,
    learning_rate,
    predict,
)
from train.metrics import evaluate  # noqa: E402
from train.model import SUBTASKS, Ensemble, ModelConfig  # noqa: E402

log = logging.getLogger("bench_train")
IMPLS = ("reference", "current", "bf16")
FP32 = resolve_precision("fp32", torch.device("cpu"))
BF16 = resolve_precision("bf16", torch.device("cpu"))


# -- the reference step ------------------------------------------------------------------------


def reference_augment(
    x: torch.Tensor, cfg: AugmentConfig, background: tuple[int, int, int], gen: torch.Generator
) -> torch.Tensor:
    """The augmentation as first written: the same factors, one broadcast op at a time."""
    xf = x.float()
    lead = x.shape[:-3]

    def u(*shape: int, r: float) -> torch.Tensor:
        return (torch.rand(*lead, *shape, generator=gen) * 2 - 1) * r

    keep = (x == torch.tensor(background, dtype=torch.uint8)).all(dim=-1, keepdim=True)
    mean = xf.mean(dim=(-3, -2, -1), keepdim=True)
    y = (xf - mean) * (1 + u(1, 1, 1, r=cfg.contrast)) + mean
    y = y * (1 + u(1, 1, 1, r=cfg.brightness)) * (1 + u(1, 1, 3, r=cfg.channel))
    y = y + u(1, 1, 1, r=cfg.offset)
    sigma = torch.rand(*lead, 1, 1, 1, generator=gen) * cfg.noise
    y = (y + torch.randn(y.shape, generator=gen) * sigma).clamp_(0, 255)
    return torch.where(keep, xf, y)


class GroupedMembers:
    """The model's training path as first written (same weights): the k images copied into one
    (B, H, W, 3k) channel stack, normalised, and a ``groups=k`` first convolution."""

    def __init__(self, model: Ensemble) -> None:
        self.model = model

    def forward_members(
        self, x: torch.Tensor, subtask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        m, (k, b, h, w, c) = self.model, x.shape
        z = x.permute(1, 2, 3, 0, 4).reshape(b, h, w, k * c)
        z = ((z.float() - m.mean.repeat(k)) / m.std.repeat(k)).permute(0, 3, 1, 2)
        z = F.conv2d(z, m.conv_w[0], m.conv_b[0], stride=m.cfg.first_stride,
                     padding=m.cfg.kernel // 2, groups=k)  # fmt: skip
        return m._heads(m._trunk_rest(F.relu(F.max_pool2d(z, 2))), subtask)


class ReferenceLearner(Learner):
    """The step as first written: augment on the 0..255 scale, then the network normalises."""

    def step(self, aug: Callable, idx_np: np.ndarray, mu: float) -> torch.Tensor:
        t = self.data
        idx = torch.from_numpy(idx_np)
        a, logit = self.model.forward_members(aug(t.crops[idx]), t.subtask[idx])
        mse = (a - t.action[idx]).pow(2).sum(-1).mean(1)
        bce = F.binary_cross_entropy_with_logits(logit, t.term[idx], reduction="none").mean(1)
        loss = mse + mu * bce
        self.opt.zero_grad(set_to_none=True)
        loss.sum().backward()
        self.opt.step()
        return loss.detach()


def make_learner(impl: str, model: Ensemble, t: TrainTensors, lr: float, wd: float) -> Learner:
    """A Learner for ``impl`` on ``model``'s weights (the optimizer is the only other state)."""
    scaler = torch.amp.GradScaler("cpu", enabled=False)
    if impl == "reference":
        opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=wd)
        return ReferenceLearner(GroupedMembers(model), opt, scaler, FP32, t)  # type: ignore[arg-type]
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=wd, fused=True)
    return Learner(model, opt, scaler, BF16 if impl == "bf16" else FP32, t)


def make_augment(impl: str, cfg: AugmentConfig, gen: torch.Generator) -> Callable:
    if impl == "reference":
        return lambda x: reference_augment(x, cfg, (0, 0, 0), gen)
    return Augmenter(cfg, (0, 0, 0), gen)


def memory_mode(impl: str) -> contextlib.AbstractContextManager:
    return contextlib.nullcontext() if impl == "reference" else keep_freed_memory()


# -- throughput -----------------------------------------------------------------------------------


def synthetic_data(n: int, size: int, seed: int) -> DemoData:
    """Crops shaped like the colour crop's output: textured disk, background (0) around it."""
    rng = np.random.default_rng(seed)
    crops = rng.integers(1, 256, (n, size, size, 3), dtype=np.uint8)
    yy, xx = np.mgrid[:size, :size] - (size - 1) / 2
    crops[:, np.hypot(yy, xx) > 0.45 * size] = 0
    return DemoData(
        crops=crops,
        action=rng.normal(size=(n, 2)).astype(np.float32),
        term=(rng.random(n) < 0.3).astype(np.float32),
        moving=np.ones(n, bool),
        subtask=rng.integers(0, 2, n).astype(np.int64),
        episode=np.zeros(n, np.int64),
    )


def gemm_peak(threads: int, n: int = 2048, reps: int = 10) -> float:
    """Best fp32 GEMM rate (GFLOP/s) of an n x n x n product on ``threads`` threads."""
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = math.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def step_flops(cfg: ModelConfig, batch: int) -> int:
    """FLOPs of one training step's forward + backward, counted by FlopCounterMode on one member
    and multiplied by k (the members are independent networks; the counter over-counts the
    input gradient of a grouped convolution by its group count, so it is not run on k)."""
    one = Ensemble(replace(cfg, members=1))
    x = torch.rand(1, batch, cfg.crop_size, cfg.crop_size, 3) * 255
    with FlopCounterMode(display=False) as counter:
        a, logit = one.forward_members(x, torch.zeros(1, batch, dtype=torch.int64))
        (a.sum() + logit.sum()).backward()
    return int(counter.get_total_flops()) * cfg.members


def throughput(
    members: int, batch: int, threads: int, rounds: int, steps: int, seed: int
) -> dict[str, Any]:
    """Seconds per step of each impl (alternating), FLOPs per step and the GEMM peak."""
    torch.set_num_threads(threads)
    cfg = ModelConfig(members=members)
    data = synthetic_data(max(512, 2 * members * batch), cfg.crop_size, seed)
    t = TrainTensors(data, torch.device("cpu"))
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    models = {impl: Ensemble(cfg) for impl in IMPLS}
    for impl in IMPLS[1:]:
        models[impl].load_state_dict(models["reference"].state_dict())
    learners = {i: make_learner(i, models[i], t, 1e-3, 1e-4) for i in IMPLS}
    augs = {i: make_augment(i, AugmentConfig(), torch.Generator().manual_seed(seed)) for i in IMPLS}

    def draw() -> np.ndarray:
        return rng.integers(0, len(data), (members, batch))

    flops = step_flops(cfg, batch)
    for impl in IMPLS:
        with memory_mode(impl):
            learners[impl].step(augs[impl], draw(), 1.0)  # warm-up
    times: dict[str, list[float]] = {i: [] for i in IMPLS}
    for r in range(rounds):
        for impl in IMPLS if r % 2 == 0 else IMPLS[::-1]:
            with memory_mode(impl):
                t0 = time.perf_counter()
                for _ in range(steps):
                    learners[impl].step(augs[impl], draw(), 1.0)
                times[impl].append((time.perf_counter() - t0) / steps)
        log.info("round %d/%d: %s", r + 1, rounds, {i: round(v[-1], 3) for i, v in times.items()})
    peak = gemm_peak(threads)
    out: dict[str, Any] = {"gemm_peak_gflops": peak, "flops_per_step": flops, "impls": {}}
    for impl in IMPLS:
        s = float(np.median(times[impl]))
        gflops = flops / s / 1e9
        out["impls"][impl] = {
            "s_per_step": s,
            "s_per_step_rounds": times[impl],
            "crops_per_s": members * batch / s,
            "gflops": gflops,
            "fraction_of_peak": gflops / peak,
        }
    ref = out["impls"]["reference"]["s_per_step"]
    out["speedup"] = {i: ref / out["impls"][i]["s_per_step"] for i in IMPLS[1:]}
    return out


# -- short fits -----------------------------------------------------------------------------------


def short_fits(store: str, members: int, epochs: int, max_steps: int | None, seed: int,
               threads: int) -> dict[str, Any]:  # fmt: skip
    """Train each impl from the same start on the same batches; held-out metrics of each."""
    torch.set_num_threads(threads)
    cfg = FitConfig(data=store, out="", model=ModelConfig(members=members), seed=seed,
                    epochs=epochs, max_steps_per_epoch=max_steps)  # fmt: skip
    t0 = time.perf_counter()
    data = load_demos(store, PreprocessConfig(), progress=False)
    load_s = time.perf_counter() - t0
    split = split_episodes(data, members, cfg.val_fraction, cfg.member_fraction, seed)
    val = data.frames_of(split.val)
    t = TrainTensors(data, torch.device("cpu"))
    pool = np.unique(np.concatenate([data.frames_of(m) for m in split.members]))
    px = data.crops[np.sort(np.random.default_rng(seed).choice(pool, 512, replace=False))]
    px = px.reshape(-1, 3).astype(np.float64)
    out: dict[str, Any] = {"store": store, "epochs": epochs, "load_s": load_s, "impls": {}}
    for impl in IMPLS:
        torch.manual_seed(seed)
        model = Ensemble(cfg.model)
        model.set_normalisation(torch.from_numpy(px.mean(0)), torch.from_numpy(px.std(0)))
        learner = make_learner(impl, model, t, cfg.lr, cfg.weight_decay)
        steps = epoch_batches(data, split, cfg.batch_size, np.random.default_rng(0), max_steps)
        total, t1 = epochs * len(steps), time.perf_counter()
        for epoch in range(epochs):
            rng = np.random.default_rng([seed, epoch])
            gen = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
            torch.manual_seed(seed * 1_000_033 + epoch)
            aug = make_augment(impl, cfg.augment, gen)
            model.train()
            with memory_mode(impl):
                batches = epoch_batches(data, split, cfg.batch_size, rng, max_steps)
                for step, idx in enumerate(batches):
                    lr = learning_rate(cfg, (epoch * len(batches) + step) / total)
                    for g in learner.opt.param_groups:
                        g["lr"] = lr
                    learner.step(aug, idx, cfg.mu)
        train_s = time.perf_counter() - t1
        a, p = predict(model, data.crops[val], data.subtask[val])
        ev = evaluate(a, p, data.action[val], data.term[val], data.moving[val],
                      data.subtask[val], cfg.omega, cfg.kappa, SUBTASKS)  # fmt: skip
        ens = ev["ensemble"]
        keys = ("angle_mean_deg", "angle_median_deg", "angle_far_mean_deg", "precision", "recall")
        out["impls"][impl] = {"train_s": train_s, "steps": total, **{k: ens[k] for k in keys}}
        log.info("%s: %.0f s, %s", impl, train_s, out["impls"][impl])
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)  # fmt: skip
    p.add_argument("--members", type=int, default=ModelConfig().members, help="k")
    p.add_argument("--batch", type=int, default=FitConfig("", "").batch_size, help="per member")
    p.add_argument("--threads", type=int, default=FitConfig("", "").threads, help="torch threads")
    p.add_argument("--rounds", type=int, default=5, help="alternating timing rounds")
    p.add_argument("--steps", type=int, default=4, help="steps per impl per round")
    p.add_argument("--seed", type=int, default=0, help="seed of weights, crops and batches")
    p.add_argument("--fit", default=None, help="demo store: also train each for --fit-epochs")
    p.add_argument("--fit-epochs", type=int, default=2, help="epochs of the short fits")
    p.add_argument("--fit-max-steps", type=int, default=None, help="cap on steps per epoch")
    p.add_argument("--fit-seed", type=int, default=4, help="seed of the short fits")
    p.add_argument("--json", default=None, help="write the results here")
    a = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    res = {
        "machine": {"threads": a.threads, "torch": torch.__version__},
        "config": {"members": a.members, "batch": a.batch, "rounds": a.rounds, "steps": a.steps},
        "throughput": throughput(a.members, a.batch, a.threads, a.rounds, a.steps, a.seed),
    }
    thr = res["throughput"]
    print(f"k = {a.members}, {a.batch} crops per member per step, {a.threads} threads; "
          f"fp32 GEMM peak {thr['gemm_peak_gflops']:.0f} GFLOP/s")  # fmt: skip
    print(f"forward + backward: {thr['flops_per_step'] / 1e9:.2f} GFLOP per step")
    print(f"{'impl':<10} {'s/step':>7} {'crops/s':>8} {'GFLOP/s':>8} {'of peak':>8}")
    for impl, r in thr["impls"].items():
        print(f"{impl:<10} {r['s_per_step']:>7.3f} {r['crops_per_s']:>8.0f} {r['gflops']:>8.1f} "
              f"{100 * r['fraction_of_peak']:>7.1f}%")  # fmt: skip
    print(
        "speed-up over the reference: "
        + ", ".join(f"{i} {v:.2f}x" for i, v in thr["speedup"].items())
    )
    if a.fit:
        res["fit"] = short_fits(a.fit, a.members, a.fit_epochs, a.fit_max_steps, a.fit_seed,
                                a.threads)  # fmt: skip
        print(f"short fits on {a.fit}: {a.fit_epochs} epochs, seed {a.fit_seed} (held-out)")
        print(f"{'impl':<10} {'train s':>8} {'angle mean':>10} {'median':>7} {'P':>6} {'R':>6}")
        for impl, r in res["fit"]["impls"].items():
            print(f"{impl:<10} {r['train_s']:>8.0f} {r['angle_mean_deg']:>10.2f} "
                  f"{r['angle_median_deg']:>7.2f} {r['precision'] or 0:>6.3f} "
                  f"{r['recall'] or 0:>6.3f}")  # fmt: skip
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
