"""The calibrated baseline (CAL): a recurrent model of where the tip really is.

Following Hwang et al. (2020): an LSTM over a short window of commanded waypoints (x, y, roll)
predicts the true tip position after the last one; a small ensemble (median) is exported to ONNX
for ``deploy.policy.cal``, which inverts it iteratively to compensate commands. Features are computed
inside the graph, so deploy feeds raw commands.

    ivs-train calibrate --data cal_A.npz --out cal_A.onnx
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from deploy.core.files import replace_into
from deploy.policy.cal import FORMAT, FORMAT_VERSION

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CalFitConfig:
    data: str  # .npz from collect.fiducial
    out: str  # ONNX file to write
    window: int = 4  # commands in the history (the paper's LSTM used the last 4)
    hidden: int = 128
    members: int = 3  # ensemble; deploy takes the median
    steps: int = 3000
    batch: int = 128
    lr: float = 3e-3
    val_fraction: float = 0.15  # the last part of the recording, held out
    seed: int = 0


class CalNet(nn.Module):
    """K LSTMs over (W, features); in-graph features and normalisation; outputs (K, N, 2)."""

    def __init__(
        self,
        window: int,
        hidden: int,
        members: int,
        centre: np.ndarray,
        scale: float,
        err_scale: float,
    ) -> None:
        super().__init__()
        self.window = window
        self.register_buffer("centre", torch.tensor(centre, dtype=torch.float32))
        self.register_buffer("scale", torch.tensor(scale, dtype=torch.float32))
        self.register_buffer("err_scale", torch.tensor(err_scale, dtype=torch.float32))
        self.lstms = nn.ModuleList([nn.LSTM(6, hidden, batch_first=True) for _ in range(members)])
        self.heads = nn.ModuleList([nn.Linear(hidden, 2) for _ in range(members)])

    def features(self, hist: torch.Tensor) -> torch.Tensor:
        xy = hist[..., :2]
        roll = hist[..., 2:3]
        rel = (xy - self.centre) / self.scale
        d = xy[:, 1:] - xy[:, :-1]
        d = torch.cat([torch.zeros_like(d[:, :1]), d], dim=1) / 10.0
        return torch.cat([rel, torch.sin(roll), torch.cos(roll), d], dim=-1)

    def member(self, k: int, hist: torch.Tensor) -> torch.Tensor:
        """Member ``k``'s predicted tip (N, 2) after the last command of ``hist``."""
        h, _ = self.lstms[k](self.features(hist))
        return hist[:, -1, :2] + self.heads[k](h[:, -1]) * self.err_scale

    def forward(self, hist: torch.Tensor) -> torch.Tensor:
        return torch.stack([self.member(k, hist) for k in range(len(self.lstms))], dim=0)


def windows(cmd: np.ndarray, tip: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray]:
    """All histories of ``w`` consecutive commands and the tip after the last one."""
    idx = np.arange(w - 1, len(cmd))
    hist = np.stack([cmd[i - w + 1 : i + 1] for i in idx]).astype(np.float32)
    return hist, tip[idx].astype(np.float32)


def fit_calibration(cfg: CalFitConfig, progress: bool = True) -> dict:
    from collect.fiducial import load

    data = load(cfg.data)
    meta = json.loads(str(data["meta"]))
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    hist, tip = windows(data["cmd"], data["tip"], cfg.window)
    n_val = int(len(hist) * cfg.val_fraction)
    tr_h, tr_t = torch.tensor(hist[:-n_val]), torch.tensor(tip[:-n_val])
    va_h, va_t = torch.tensor(hist[-n_val:]), torch.tensor(tip[-n_val:])
    err = tip[:-n_val] - hist[:-n_val, -1, :2]
    centre = hist[:-n_val, -1, :2].mean(axis=0)
    net = CalNet(cfg.window, cfg.hidden, cfg.members, centre, 50.0, float(np.abs(err).max()) + 1e-3)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    t0 = time.perf_counter()
    it = range(cfg.steps)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="fit CAL", unit="step")
    for _ in it:
        # Each member sees its own bootstrap batch.
        loss = 0.0
        for k in range(cfg.members):
            b = torch.tensor(rng.integers(0, len(tr_h), cfg.batch))
            pred = net.member(k, tr_h[b])
            loss = loss + ((pred - tr_t[b]) ** 2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    net.eval()
    with torch.no_grad():
        pv = net(va_h).median(dim=0).values.numpy()
    before = np.linalg.norm(va_t.numpy() - va_h[:, -1, :2].numpy(), axis=1)
    after = np.linalg.norm(va_t.numpy() - pv, axis=1)
    report = {
        "instrument": meta.get("instrument"),
        "samples": int(len(data["cmd"])),
        "val_samples": int(n_val),
        "train_time_s": time.perf_counter() - t0,
        "val_error_before_mm": float(before.mean()),
        "val_error_after_mm": float(after.mean()),
        "val_p95_after_mm": float(np.percentile(after, 95)),
    }
    export_calibration(net, cfg, meta, report)
    log.info(
        "CAL %s: tip error %.2f -> %.2f mm on held-out motion",
        meta.get("instrument"),
        before.mean(),
        after.mean(),
    )
    return report


def export_calibration(net: CalNet, cfg: CalFitConfig, data_meta: dict, report: dict) -> Path:
    import onnx

    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    dummy = torch.zeros(1, cfg.window, 3)
    torch.onnx.export(
        net,
        (dummy,),
        str(tmp),
        input_names=["history"],
        output_names=["tip"],
        dynamic_axes={"history": {0: "n"}, "tip": {1: "n"}},
        opset_version=17,
        dynamo=False,
    )
    model = onnx.load(str(tmp))
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "window": cfg.window,
        "members": cfg.members,
        "instrument": data_meta.get("instrument"),
        "fit": asdict(cfg),
        "report": report,
    }
    entry = model.metadata_props.add()
    entry.key, entry.value = "ivs_cal", json.dumps(meta)
    onnx.save(model, str(tmp))
    replace_into(tmp, out)
    return out
