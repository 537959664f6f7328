"""Deterministic synthetic demonstrations, for tests and benchmarks that need no simulator.

`rendered_like_frame` draws a frame with the statistics that matter to compression (a red board
with smooth shading, pegs, blocks, blur and per-pixel noise); `synthetic_episode` makes a whole
episode whose content depends only on its index, so a test can regenerate what a killed writer
must have committed. ``python -m collect.synthetic STORE`` is the writer the SIGKILL tests kill.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any

import cv2
import numpy as np

from collect.store import DemoWriter

log = logging.getLogger(__name__)

PX_PER_MM = 7.5


def camera_attrs(width: int, height: int) -> dict[str, Any]:
    """A top-down camera: u = 7.5 x, v = height - 7.5 y (y up in the base frame)."""
    return {
        "width": width,
        "height": height,
        "world_to_pixel": [[PX_PER_MM, 0.0, 0.0], [0.0, -PX_PER_MM, float(height)]],
        "intrinsics": None,
        "model": "synthetic top-down orthographic",
    }


def store_attrs(width: int = 768, height: int = 480) -> dict[str, Any]:
    """Root attrs for a synthetic store."""
    return {
        "fps": 5.0,
        "camera": camera_attrs(width, height),
        "producer": {"backend": "synthetic"},
    }


def rendered_like_frame(
    rng: np.random.Generator, height: int = 480, width: int = 768, noise: float = 3.0
) -> np.ndarray:
    """A uint8 (H, W, 3) frame like a render of the red peg board with sensor noise."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    phase = rng.uniform(0, 2 * np.pi)
    shade = 0.85 + 0.15 * np.sin(xx / (0.4 * width) + phase) * np.cos(yy / (0.4 * height))
    img = shade[..., None] * np.array([170, 35, 30], np.float32)
    s = width / 768
    for _ in range(12):
        c = (int(rng.uniform(0.07, 0.93) * width), int(rng.uniform(0.1, 0.9) * height))
        cv2.circle(img, c, max(1, int(15 * s)), (200, 60, 50), -1, cv2.LINE_AA)
    for _ in range(4):
        c = rng.uniform([0.1 * width, 0.1 * height], [0.9 * width, 0.9 * height])
        a = rng.uniform(0, 2 * np.pi) + np.arange(3) * 2 * np.pi / 3
        pts = (c + 84 * s * np.stack([np.cos(a), np.sin(a)], 1)).astype(np.int32)
        cv2.fillPoly(img, [pts], (140, 25, 25), cv2.LINE_AA)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    img += rng.normal(0.0, noise, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def synthetic_episode(
    index: int, height: int = 48, width: int = 64, base_seed: int = 0
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(meta, frames) of episode ``index``: the same index always gives the same episode."""
    rng = np.random.default_rng([base_seed, index])
    subtask = ("pick", "place")[index % 2]
    peg = (index // 2) % 12
    n = int(rng.integers(6, 18)) if subtask == "pick" else int(rng.integers(3, 12))
    meta = {
        "subtask": subtask,
        "peg": peg,
        "peg_px": rng.uniform(0, [width, height]).tolist(),
        "instrument": "synthetic",
        "operator": "synthetic",
        "seed": index,
        "start_time": 1.7e9 + index,
    }
    xy = np.cumsum(rng.normal(0, 0.5, (n, 2)), 0).astype(np.float32) + 40
    frames = [
        {
            "rgb": rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
            "encoder_xy": xy[i],
            "roll": np.float32(rng.uniform(-1, 1)),
            "jaw_open": int(subtask == "place"),
            "t": 0.2 * i,
            "sim_true_tip_xy": xy[i] + 0.5,
        }
        for i in range(n)
    ]
    return meta, frames


def write_synthetic(
    path: str, episodes: int, *, height: int = 48, width: int = 64, durable: bool = False
) -> int:
    """Append synthetic episodes until the store holds ``episodes``; returns the count.

    Prints ``committed <index>`` after each commit (flushed), so a parent can tell what it must
    find after killing us.
    """
    with DemoWriter.open(path, attrs=store_attrs(width, height), durable=durable) as w:
        while w.num_episodes < episodes:
            i = commit_synthetic_episode(w, w.num_episodes, height, width)
            print(f"committed {i}", flush=True)
        return w.num_episodes


def commit_synthetic_episode(w: DemoWriter, seed: int, height: int, width: int) -> int:
    """Records and commits synthetic episode ``seed`` through an open writer; its index."""
    meta, frames = synthetic_episode(seed, height, width)
    w.begin_episode(meta)
    for f in frames:
        w.add_frame(**f)
    return w.commit_episode()


def main(argv: list[str] | None = None) -> int:
    """``python -m collect.synthetic STORE --episodes N``."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("store")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--height", type=int, default=48)
    p.add_argument("--width", type=int, default=64)
    p.add_argument("--durable", action="store_true")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    write_synthetic(a.store, a.episodes, height=a.height, width=a.width, durable=a.durable)
    return 0


if __name__ == "__main__":
    sys.exit(main())
