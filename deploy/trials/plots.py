"""Pictures of evaluation results (matplotlib, imported only here)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deploy.trials.stats import wilson_interval

KINDS = ("pick", "place", "transfer")


def pyplot():
    """matplotlib.pyplot on the headless backend, or an ImportError saying what to install."""
    try:
        import matplotlib
    except ImportError as e:
        raise ImportError("plots need matplotlib: pip install matplotlib") from e
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: str | Path) -> Path:
    """Lay out, write as PNG (the folder is made) and close ``fig``."""
    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


def cell_label(summary: dict) -> str:
    """``"ivs@A (30 trials)"``."""
    return f"{summary['policy']}@{summary['instrument']} ({summary['trials']} trials)"


def plot_eval(summaries: list[dict], path: str | Path, title: str | None = None) -> Path:
    """Pick, place and transfer success per evaluation cell, with 95 % Wilson intervals."""
    if not summaries:
        raise ValueError("nothing to plot")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(max(6.0, 3.0 + 1.2 * len(summaries)), 4.2))
    width = 0.8 / len(summaries)
    x = np.arange(len(KINDS))
    for j, s in enumerate(summaries):
        rates, lo, hi = [], [], []
        for kind in KINDS:
            k, n = s[f"{kind}s_succeeded"], s[f"{kind}s_attempted"]
            r = k / n if n else 0.0
            a, b = wilson_interval(k, n)
            rates.append(100 * r)
            lo.append(100 * (r - a))
            hi.append(100 * (b - r))
        pos = x + (j - (len(summaries) - 1) / 2) * width
        ax.bar(pos, rates, width, yerr=[lo, hi], capsize=3, label=cell_label(s))
    ax.set_xticks(x, [f"{k} success" for k in KINDS])
    ax.set_xlabel("subtask")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.legend(
        title="policy@instrument (error bars: 95 % Wilson interval)", fontsize=8,
        title_fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=min(3, len(summaries)),
    )  # fmt: skip
    ax.set_title(title or "Peg transfer in the simulator", fontsize=10)
    return _save(plt, fig, path)


def plot_sweep(cells: list, path: str | Path, title: str | None = None) -> Path:
    """Transfer success of every sweep cell (``deploy.sweeps.chunks.CellResult``), one bar per cell
    with its 95 % Wilson interval, coloured by grid."""
    if not cells:
        raise ValueError("nothing to plot")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.0, 1.2 + 0.32 * len(cells)))
    grids = list(dict.fromkeys(c.cell.grid for c in cells))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, c in enumerate(cells):
        k, n = c.summary["transfers_succeeded"], c.summary["transfers_attempted"]
        r = k / n if n else 0.0
        lo, hi = wilson_interval(k, n)
        colour = colours[grids.index(c.cell.grid) % len(colours)]
        ax.barh(i, 100 * r, xerr=[[100 * (r - lo)], [100 * (hi - r)]], capsize=2, color=colour)
        ax.text(1, i, f"{100 * r:.1f} % ({k}/{n})", va="center", fontsize=7, color="white")
    ax.set_yticks(range(len(cells)), [c.cell.label for c in cells], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlim(0, 105)
    ax.set_xlabel("transfer success (%), error bars: 95 % Wilson interval")
    ax.set_title(title or "Sweep", fontsize=10)
    return _save(plt, fig, path)
