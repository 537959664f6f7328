"""Re-run one evaluation trial deterministically and render it (``ivs-deploy replay``).

Trial ``seed`` of ``ivs-deploy eval --seed S`` is the same world, policy and outcome as
``replay --seed S+i``: both go through ``deploy.trials.eval.run_one_trial``. The video comes from the
shared renderer ``deploy.vision.video``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from deploy.trials.eval import EvalConfig, run_one_trial, trial_row
from deploy.vision.video import FrameGrabClock, write_video


@dataclass(frozen=True)
class ReplayConfig:
    """One trial to re-run and where to write its video."""

    out: Path  # .mp4, .gif or .png (one frame)
    seed: int = 0  # the trial's seed, as in eval's per-trial rows
    eval: EvalConfig = field(default_factory=EvalConfig)  # policy, instrument, model
    period_s: float = 0.25  # simulated seconds between video frames
    fps: float = 12.0  # playback rate of the video
    max_frames: int | None = None  # keep only the first N frames (short GIFs)
    frame_png: Path | None = None  # also write one frame (the middle one) as PNG
    width: int = 416  # video width in px (height keeps the camera's aspect ratio)

    def __post_init__(self) -> None:
        for path in (self.out, self.frame_png):
            if path is not None and Path(path).suffix.lower() not in (".mp4", ".gif", ".png"):
                raise ValueError(f"{path}: video must end in .mp4, .gif or .png")
        if self.width < 16:
            raise ValueError(f"width must be >= 16 px, got {self.width}")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {self.max_frames}")


def replay(cfg: ReplayConfig) -> dict:
    """Run the trial, write the video, return the trial's row and what was written."""
    ecfg = cfg.eval
    label = f"{ecfg.policy}@{Path(ecfg.instrument).stem} seed {cfg.seed}"
    grab: list[FrameGrabClock] = []

    def wrap(session) -> FrameGrabClock:
        h, w = session.camera.shape  # not camera.read(): that would fix a frame early
        size = (cfg.width, max(1, round(cfg.width * h / w)))
        # world.render, not camera.read: the grab must not change what the policy sees
        source = session.world.render
        grab.append(FrameGrabClock(session.clock, source, cfg.period_s, size, lambda: label))
        return grab[0]

    trial, _ = run_one_trial(ecfg, cfg.seed, wrap_clock=wrap)
    frames = grab[0].frames[: cfg.max_frames] if cfg.max_frames else grab[0].frames
    out = write_video(frames, cfg.out, cfg.fps)
    result = {"row": trial_row(trial), "frames": len(frames), "out": str(out)}
    if cfg.frame_png:
        result["frame_png"] = str(write_video(frames, cfg.frame_png))
    return result
