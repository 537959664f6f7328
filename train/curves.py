"""Training-curve plot of a run's history (matplotlib, headless)."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the backend)
import numpy as np  # noqa: E402

from train.checkpoint import atomic_write_bytes  # noqa: E402

__all__ = ["plot_curves"]


def _series(history: list[dict[str, Any]], get: Any) -> np.ndarray:
    vals = [get(h) for h in history]
    return np.array([np.nan if v is None else v for v in vals], dtype=float)


def plot_curves(history: list[dict[str, Any]], path: str | Path) -> None:
    """Losses, action angle error and termination precision/recall per epoch, to a PNG."""
    if not history:
        return
    ep = np.array([h["epoch"] for h in history])
    k = len(history[0]["train_loss"])
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.12, top=0.9, wspace=0.2)
    ax = axes[0]
    for i in range(k):
        ax.plot(ep, [h["train_loss"][i] for h in history], color=f"C{i}", lw=1, label=f"train m{i}")
        ax.plot(
            ep,
            _series(history, lambda h, i=i: h["val"]["members"][i]["action_mse"]),
            color=f"C{i}",
            lw=1,
            ls="--",
        )
    ax.set(title="loss (train: MSE + mu BCE; dashed: val action MSE)", xlabel="epoch")
    ax.legend(fontsize=7)
    ax = axes[1]
    for i in range(k):
        ax.plot(
            ep,
            _series(history, lambda h, i=i: h["val"]["members"][i]["angle_mean_deg"]),
            color=f"C{i}",
            lw=1,
            alpha=0.6,
        )
    ax.plot(
        ep,
        _series(history, lambda h: h["val"]["ensemble"]["angle_mean_deg"]),
        "k-",
        lw=2,
        label="ensemble mean",
    )
    ax.plot(
        ep,
        _series(history, lambda h: h["val"]["ensemble"]["angle_median_deg"]),
        "k:",
        lw=2,
        label="ensemble median",
    )
    ax.set(title="val action angle error (deg)", xlabel="epoch")
    ax.legend(fontsize=7)
    ax = axes[2]
    ax.plot(
        ep,
        _series(history, lambda h: h["val"]["ensemble"]["precision"]),
        "b-",
        lw=2,
        label="ensemble precision",
    )
    ax.plot(
        ep,
        _series(history, lambda h: h["val"]["ensemble"]["recall"]),
        "r-",
        lw=2,
        label="ensemble recall",
    )
    for i in range(k):
        ax.plot(
            ep,
            _series(history, lambda h, i=i: h["val"]["members"][i]["precision"]),
            "b-",
            lw=0.7,
            alpha=0.4,
        )
        ax.plot(
            ep,
            _series(history, lambda h, i=i: h["val"]["members"][i]["recall"]),
            "r-",
            lw=0.7,
            alpha=0.4,
        )
    kappa, omega = history[-1]["val"]["kappa"], history[-1]["val"]["omega"]
    ax.set(title=f"val termination (omega={omega}, kappa={kappa})", xlabel="epoch", ylim=(0, 1.02))
    ax.legend(fontsize=7)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
