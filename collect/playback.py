"""Play a recorded episode back as a camera (``deploy.vision.camera.PlaybackCamera``), for dry runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from collect.store import DemoReader
from deploy.core.interfaces import Clock
from deploy.vision.camera import CameraConfig, PlaybackCamera


def frames_from_demo_store(path: str | Path, episode: int) -> np.ndarray:
    """The RGB frames (T, H, W, 3) uint8 of one recorded episode."""
    reader = DemoReader(path)
    if not 0 <= episode < len(reader):
        raise ValueError(f"{path}: episode {episode} out of range (store has {len(reader)})")
    return np.asarray(reader.episode(episode).data["rgb"])


def demo_store_camera(
    path: str | Path,
    episode: int,
    cfg: CameraConfig = CameraConfig(),
    clock: Clock | None = None,
    fps: float | None = None,
    loop: bool = False,
) -> PlaybackCamera:
    """A fake camera that plays back one episode of a demo store."""
    return PlaybackCamera(frames_from_demo_store(path, episode), cfg, clock, fps=fps, loop=loop)
