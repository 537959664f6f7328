"""A tiny, learnable demo store for tests and smoke runs (written through ``DemoWriter``).

Each episode shows a red board with a darker peg at ``peg_px`` and a grey tool disk that walks
in straight steps from a random start within 5 mm of its goal (above the peg, plus a fixed
per-subtask offset) to the goal. ``encoder_xy`` is the tool position, so the action labels
point from the tool towards the goal as seen in the image. Frames are small (default 64 x 64)
so that a few gradient steps take well under a second.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from collect.store import DemoWriter

__all__ = ["write_tiny_store"]

GOAL_OFFSET_MM = {"pick": (1.5, 0.0), "place": (0.0, 0.0)}


def write_tiny_store(
    path: str | Path,
    episodes: int = 12,
    size: int = 64,
    px_per_mm: float = 2.5,
    seed: int = 0,
    frames: tuple[int, int] = (4, 9),
    subtasks: tuple[str, ...] = ("pick", "place"),
) -> Path:
    """Write ``episodes`` (cycling through ``subtasks``: alternating pick/place) to a new store
    at ``path``; returns it."""
    path = Path(path)
    rng = np.random.default_rng(seed)
    attrs = {
        "fps": 5.0,
        "camera": {
            "width": size,
            "height": size,
            "world_to_pixel": [[px_per_mm, 0.0, size / 2], [0.0, px_per_mm, size / 2]],
            "model": "tiny synthetic",
        },
        "producer": {"backend": "train.tiny_store"},
    }
    with DemoWriter.open(path, attrs=attrs, durable=False) as w:
        for i in range(episodes):
            subtask = subtasks[i % len(subtasks)]
            peg_px = np.array([size / 2, size / 2]) + rng.uniform(-6, 6, 2)
            goal = np.asarray(GOAL_OFFSET_MM[subtask])
            start = goal + rng.uniform(1.5, 5.0) * _unit(rng.uniform(0, 2 * np.pi))
            n = int(rng.integers(*frames))
            xy = (
                np.linspace(start, goal, n)
                + rng.normal(0, 0.05, (n, 2)) * (np.arange(n) < n - 1)[:, None]
            )
            shade = rng.uniform(0.85, 1.15)
            w.begin_episode(
                {
                    "subtask": subtask,
                    "peg": i % 12,
                    "peg_px": peg_px.tolist(),
                    "instrument": "tiny",
                    "operator": "scripted",
                    "seed": seed * 1000 + i,
                }
            )
            for t in range(n):
                w.add_frame(
                    rgb=_frame(size, peg_px, peg_px + xy[t] * px_per_mm, shade, rng),
                    encoder_xy=xy[t].astype(np.float32),
                    roll=np.float32(0.0),
                    jaw_open=int(subtask == "pick"),
                    t=0.2 * t,
                )
            w.commit_episode()
    return path


def _unit(a: float) -> np.ndarray:
    return np.array([np.cos(a), np.sin(a)])


def _frame(
    size: int, peg_px: np.ndarray, tool_px: np.ndarray, shade: float, rng: np.random.Generator
) -> np.ndarray:
    img = np.empty((size, size, 3), np.float32)
    img[:] = np.array([168, 38, 36]) * shade
    c = tuple(int(round(v * 16)) for v in peg_px)
    cv2.circle(img, c, 3 * 16, (196 * shade, 52 * shade, 46 * shade), -1, cv2.LINE_AA, 4)
    c = tuple(int(round(v * 16)) for v in tool_px)
    cv2.circle(img, c, 4 * 16, (150, 152, 158), -1, cv2.LINE_AA, 4)
    img += rng.normal(0, 2.0, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)
