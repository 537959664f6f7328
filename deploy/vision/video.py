"""Render a simulated trial as a video: the one renderer behind ``ivs-deploy replay`` and the
trial video of ``scripts/reproduce.py``.

``FrameGrabClock`` wraps the loop's clock: every ``period_s`` of simulated time it grabs a frame
from ``source`` (downscaled, with the time and a caption written on it). Sleeping in pieces steps
the same fixed physics steps, so a trial run through this clock is the same trial as without
it — provided ``source`` does not disturb what the policy sees. The simulated camera renders a
frame on its first read within a camera period and serves that frame for the rest of the period,
so grab with ``world.render`` (a pure function of the state and the step count), not with
``camera.read``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from deploy.core.interfaces import Clock


class FrameGrabClock:
    """A ``Clock`` that records ``source()`` (an RGB frame) every ``period_s`` while the loop
    sleeps."""

    def __init__(
        self,
        clock: Clock,
        source: Callable[[], np.ndarray],
        period_s: float = 0.25,
        size: tuple[int, int] = (416, 272),
        caption: Callable[[], str] | None = None,
    ) -> None:
        if period_s <= 0:
            raise ValueError(f"period_s must be positive, got {period_s}")
        self._clock, self._source = clock, source
        self.period_s, self.size, self.caption = period_s, size, caption
        self.next_t = 0.0
        self.frames: list[np.ndarray] = []

    def now(self) -> float:
        return self._clock.now()

    def sleep_until(self, t: float) -> None:
        while self.next_t <= t:
            self._clock.sleep_until(self.next_t)
            self.frames.append(self._grab())
            self.next_t += self.period_s
        self._clock.sleep_until(t)

    def _grab(self) -> np.ndarray:
        import cv2

        img = cv2.resize(self._source(), self.size, interpolation=cv2.INTER_AREA)
        text = f"t = {self._clock.now():5.1f} s" + (f"  {self.caption()}" if self.caption else "")
        for colour, (x, y) in (((0, 0, 0), (7, 17)), ((255, 255, 255), (6, 16))):
            cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
        return img


def legend_bar(width: int, items: list[tuple[tuple[int, int, int], str]]) -> np.ndarray:
    """A dark RGB strip ``width`` px wide with a colour swatch and a text per item: the key
    drawn under the pictures (``strip.png``, ``ivs-collect view`` sheets)."""
    import cv2

    bar = np.full((26, width, 3), 32, dtype=np.uint8)
    x = 8
    for colour, text in items:
        cv2.rectangle(bar, (x, 8), (x + 14, 20), colour, -1)
        cv2.putText(
            bar, text, (x + 20, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (235, 235, 235), 1, cv2.LINE_AA
        )
        x += 30 + 8 * len(text)
    return bar


def write_video(frames: list[np.ndarray], path: str | Path, fps: float = 12.0) -> Path:
    """Write RGB frames as ``.mp4`` (OpenCV), ``.gif`` (imageio) or ``.png`` (the middle frame)."""
    import cv2

    if not frames:
        raise ValueError("no frames to write")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    suffix = p.suffix.lower()
    if suffix == ".png":
        if not cv2.imwrite(str(p), cv2.cvtColor(frames[len(frames) // 2], cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {p}")
    elif suffix == ".gif":
        try:
            import imageio.v2 as imageio
        except ImportError as e:
            raise ImportError("writing a GIF needs imageio: pip install imageio") from e
        imageio.mimsave(p, frames, duration=1.0 / fps, loop=0)
    elif suffix == ".mp4":
        h, w = frames[0].shape[:2]
        video = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        if not video.isOpened():
            raise OSError(f"could not open {p} for writing")
        for f in frames:
            video.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        video.release()
    else:
        raise ValueError(f"{p}: video must end in .mp4, .gif or .png")
    return p
