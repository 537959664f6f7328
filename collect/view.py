"""Look at a demo store: a contact sheet (PNG) or an animation (GIF) of one episode's frames,
with the tool's recorded path and the target peg drawn on (``ivs-collect view``).

The tool path is the recorded ``encoder_xy`` mapped through the store's camera affine
(``attrs["camera"]["world_to_pixel"]``); the true tip (``sim_true_tip_xy``), where the simulator
recorded it, is drawn too, so the gap between the two is the cable error the policy corrects.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from collect.protocol import camera_affine
from collect.store import DemoReader
from deploy.vision.video import legend_bar

TARGET = (60, 230, 60)  # green: the target peg (meta peg_px)
ENCODER = (80, 160, 255)  # blue: the tool path from the encoders
TRUE_TIP = (255, 220, 60)  # yellow: the true tip (simulated stores only)


@dataclass(frozen=True)
class ViewConfig:
    """Which episode to draw and how."""

    store: Path
    out: Path  # .png: contact sheet; .gif: one frame per recorded frame
    episode: int = 0  # index into the store; negative counts from the end
    columns: int = 6  # contact sheet: frames per row
    max_frames: int = 24  # at most this many frames, evenly spread over the episode
    tile_px: int = 240  # width of one frame in the output
    crop_mm: float = 15.0  # show this many mm each side of the target peg (0: the whole frame)

    def __post_init__(self) -> None:
        for name in ("columns", "max_frames", "tile_px"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


def _to_px(affine: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return np.asarray(xy, dtype=float) @ affine[:, :2].T + affine[:, 2]


def _draw(
    cv2, img: np.ndarray, peg_px, paths: list[tuple[np.ndarray, tuple]], upto: int, label: str
):
    out = img.copy()
    u, v = (int(round(c)) for c in peg_px)
    cv2.drawMarker(out, (u, v), TARGET, cv2.MARKER_CROSS, 16, 1, cv2.LINE_AA)
    cv2.circle(out, (u, v), 15, TARGET, 1, cv2.LINE_AA)
    for px, colour in paths:
        pts = np.round(px[: upto + 1]).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [pts], False, colour, 1, cv2.LINE_AA)
        cv2.circle(out, tuple(int(c) for c in pts[-1, 0]), 3, colour, -1, cv2.LINE_AA)
    return out, label


def _label(cv2, img: np.ndarray, text: str) -> np.ndarray:
    for colour, (x, y) in (((0, 0, 0), (7, 21)), ((255, 255, 255), (6, 20))):
        cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.55, colour, 1, cv2.LINE_AA)
    return img


def _crop_box(
    affine: np.ndarray | None, peg_px, half_mm: float, shape
) -> tuple[int, int, int, int]:
    """A square around the target peg, ``half_mm`` each side (the whole frame without a map)."""
    h, w = shape[:2]
    if affine is None or half_mm <= 0:
        return 0, 0, w, h
    half = int(round(half_mm * float(np.linalg.norm(affine[:, 0]))))
    u, v = (int(round(c)) for c in peg_px)
    x0, y0 = (
        min(max(0, u - half), max(0, w - 2 * half)),
        min(max(0, v - half), max(0, h - 2 * half)),
    )
    return x0, y0, min(w, x0 + 2 * half), min(h, y0 + 2 * half)


def render_episode(cfg: ViewConfig) -> dict:
    """Draw the episode; returns what was drawn (episode metadata and frame count)."""
    import cv2

    reader = DemoReader(cfg.store)
    n = len(reader)
    if not -n <= cfg.episode < n:
        raise ValueError(f"{cfg.store}: episode {cfg.episode} out of range (store has {n})")
    i = cfg.episode % n
    ep = reader.episode(i)
    rgb = np.asarray(ep.data["rgb"])
    affine = camera_affine(reader.attrs)
    paths: list[tuple[np.ndarray, tuple]] = []
    if affine is not None:
        paths.append((_to_px(affine, ep.data["encoder_xy"]), ENCODER))
        if "sim_true_tip_xy" in ep.data:
            paths.append((_to_px(affine, ep.data["sim_true_tip_xy"]), TRUE_TIP))
    meta = ep.meta
    picks = np.unique(
        np.linspace(0, len(rgb) - 1, min(cfg.max_frames, len(rgb))).round().astype(int)
    )
    x0, y0, x1, y1 = _crop_box(affine, meta["peg_px"], cfg.crop_mm, rgb.shape[1:])
    size = (cfg.tile_px, max(1, round(cfg.tile_px * (y1 - y0) / (x1 - x0))))
    tiles = []
    for j in picks:
        img, text = _draw(cv2, rgb[j], meta["peg_px"], paths, int(j), f"{j + 1}/{len(rgb)}")
        img = cv2.resize(img[y0:y1, x0:x1], size, interpolation=cv2.INTER_AREA)
        tiles.append(_label(cv2, img, text))
    title = (
        f"episode {i}: {meta['subtask']} peg {meta['peg']}, instrument {meta['instrument']}, "
        f"{meta['operator']}, {len(rgb)} frames"
    )
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".gif":
        try:
            import imageio.v2 as imageio
        except ImportError as e:
            raise ImportError("writing a GIF needs imageio: pip install imageio") from e
        fps = float(reader.attrs.get("fps") or 5.0)
        imageio.mimsave(out, tiles, duration=1.0 / fps, loop=0)
    elif out.suffix.lower() == ".png":
        cols = min(cfg.columns, len(tiles))
        blank = np.zeros_like(tiles[0])
        rows = [
            np.concatenate((tiles[r : r + cols] + [blank] * cols)[:cols], axis=1)
            for r in range(0, len(tiles), cols)
        ]
        sheet = np.concatenate(rows, axis=0)
        head = _label(cv2, np.full((30, sheet.shape[1], 3), 32, dtype=np.uint8), title)
        key = [(TARGET, "target peg"), (ENCODER, "tool (encoders)")]
        key += [(TRUE_TIP, "true tip (sim)")] if len(paths) > 1 else []
        sheet = np.concatenate([head, sheet, legend_bar(sheet.shape[1], key)], axis=0)
        if not cv2.imwrite(str(out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {out}")
    else:
        raise ValueError(f"{out}: the picture must end in .png (contact sheet) or .gif")
    return {"out": str(out), "episode": i, "frames": len(rgb), "drawn": len(tiles), "title": title}
