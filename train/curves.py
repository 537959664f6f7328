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


def _member(key: str, i: int) -> Any:
    return lambda h: h["val"]["members"][i][key]


def _ensemble(key: str) -> Any:
    return lambda h: h["val"]["ensemble"][key]


def _lines(ax: Any, ep: np.ndarray, history: list[dict[str, Any]], specs: list[tuple]) -> None:
    """One line per spec: (getter, matplotlib format, line width, label or None, alpha)."""
    for get, fmt, lw, label, alpha in specs:
        ax.plot(ep, _series(history, get), fmt, lw=lw, label=label, alpha=alpha)


def plot_curves(
    history: list[dict[str, Any]],
    path: str | Path,
    exported: tuple[float, int] | None = None,
) -> None:
    """Losses, action angle error and termination precision/recall per epoch, to a PNG.

    Precision and recall are computed at the validation's omega / kappa; ``exported`` (omega,
    kappa) names the defaults the exported model carries, when they differ."""
    if not history:
        return
    ep = np.array([h["epoch"] for h in history])
    k = len(history[0]["train_loss"])
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.13, top=0.88, wspace=0.22)

    ax = axes[0]
    for i in range(k):
        ax.plot(ep, [h["train_loss"][i] for h in history], color=f"C{i}", lw=1, label=f"train m{i}")
        ax.plot(ep, _series(history, _member("action_mse", i)), color=f"C{i}", lw=1, ls="--")
    ax.set(title="loss (solid: train MSE + mu BCE; dashed: val action MSE)", xlabel="epoch",
           ylabel="loss")  # fmt: skip
    ax.legend(fontsize=7, title="member", title_fontsize=7)

    ax = axes[1]
    for i in range(k):
        ax.plot(ep, _series(history, _member("angle_mean_deg", i)), color=f"C{i}", lw=1, alpha=0.6)
    _lines(ax, ep, history, [
        (_ensemble("angle_mean_deg"), "k-", 2, "ensemble mean", 1.0),
        (_ensemble("angle_median_deg"), "k:", 2, "ensemble median", 1.0),
    ])  # fmt: skip
    ax.set(title="val action angle error (thin: members)", xlabel="epoch",
           ylabel="angle error (deg)")  # fmt: skip
    ax.legend(fontsize=7)

    ax = axes[2]
    _lines(ax, ep, history, [
        (_ensemble("precision"), "b-", 2, "ensemble precision", 1.0),
        (_ensemble("recall"), "r-", 2, "ensemble recall", 1.0),
    ])  # fmt: skip
    for i in range(k):
        _lines(ax, ep, history, [
            (_member("precision", i), "b-", 0.7, None, 0.4),
            (_member("recall", i), "r-", 0.7, None, 0.4),
        ])  # fmt: skip
    kappa, omega = history[-1]["val"]["kappa"], history[-1]["val"]["omega"]
    title = f"val termination at omega={omega:g}, kappa={kappa}"
    if exported and (float(exported[0]), int(exported[1])) != (float(omega), int(kappa)):
        title += f"\n(exported model: omega={exported[0]:g}, kappa={exported[1]})"
    ax.set(title=title, xlabel="epoch", ylabel="precision / recall", ylim=(0, 1.02))
    ax.legend(fontsize=7)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
