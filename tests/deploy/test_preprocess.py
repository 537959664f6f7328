"""deploy/policy/preprocess.py: the crop + colour crop shared by train and deploy."""

from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import FrozenInstanceError

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deploy.policy.preprocess import PreprocessConfig, crop_origin, preprocess, red_mask

RED = (168, 38, 36)  # the renderer's board colour
GREY = (150, 152, 158)  # the renderer's shaft colour


def coded_frame(h: int = 120, w: int = 160) -> np.ndarray:
    """A non-red frame whose pixels encode their own (u, v) in green and blue."""
    v, u = np.mgrid[0:h, 0:w]
    return np.stack([np.zeros_like(u), u, v], axis=-1).astype(np.uint8)


def test_config_round_trip_and_frozen() -> None:
    cfg = PreprocessConfig(crop_size=64, radius_px=20.5, background=(1, 2, 3))
    d = cfg.to_dict()
    assert d["background"] == [1, 2, 3]
    assert PreprocessConfig.from_dict(d) == cfg
    with pytest.raises(FrozenInstanceError):
        cfg.crop_size = 3  # type: ignore[misc]
    # The defaults are the paper's: 150 px crop, block-sized radius at 7.5 px/mm.
    assert PreprocessConfig().crop_size == 150
    assert PreprocessConfig().radius_px == pytest.approx(10.5 * 7.5)


@pytest.mark.parametrize(
    "change, match",
    [
        ({"crop_size": 0}, "crop_size"),
        ({"crop_size": 1.5}, "crop_size"),
        ({"radius_px": -1}, "radius_px"),
        ({"radius_px": float("nan")}, "radius_px"),
        ({"red_hue_low": 200}, "red_hue_low"),
        ({"red_sat_min": 256}, "red_sat_min"),
        ({"background": [0, 0]}, "background"),
        ({"background": [0, 0, 300]}, "background"),
        ({"background": "black"}, "background"),
        ({"extra": 1}, "unknown"),
    ],
)
def test_from_dict_validates(change: dict, match: str) -> None:
    d = {**PreprocessConfig().to_dict(), **change}
    with pytest.raises(ValueError, match=match):
        PreprocessConfig.from_dict(d)


def test_from_dict_rejects_missing_field() -> None:
    d = PreprocessConfig().to_dict()
    del d["radius_px"]
    with pytest.raises(ValueError, match="missing"):
        PreprocessConfig.from_dict(d)


def test_crop_is_centred_on_the_peg() -> None:
    img = coded_frame()
    cfg = PreprocessConfig(crop_size=32, radius_px=5.0)
    out = preprocess(img, (70.4, 50.6), cfg)  # rounds to (70, 51)
    assert out.shape == (32, 32, 3) and out.dtype == np.uint8
    assert tuple(out[16, 16]) == (0, 70, 51)
    assert tuple(out[0, 0]) == (0, 70 - 16, 51 - 16)
    assert crop_origin((70.5, 50.5), 32) == (71 - 16, 51 - 16)  # round half up


def test_padding_outside_the_frame_is_background() -> None:
    img = coded_frame(40, 50)
    cfg = PreprocessConfig(crop_size=30, radius_px=100.0, background=(9, 8, 7))
    out = preprocess(img, (0.0, 0.0), cfg)
    assert np.all(out[:15, :, :] == (9, 8, 7)) and np.all(out[:, :15, :] == (9, 8, 7))
    assert np.array_equal(out[15:, 15:], img[:15, :15])
    far = preprocess(img, (-500.0, 1e4), cfg)
    assert np.all(far == (9, 8, 7))


def test_colour_crop_removes_far_red_and_keeps_the_tool() -> None:
    img = np.empty((200, 200, 3), np.uint8)
    img[:] = RED
    img[30:50, 30:50] = GREY  # the tool, far from the peg (crop rows/cols 5..24)
    cfg = PreprocessConfig(crop_size=150, radius_px=40.0)
    out = preprocess(img, (100.0, 100.0), cfg)
    v, u = np.mgrid[0:150, 0:150]
    d = np.hypot(u - 75, v - 75)
    is_bg = np.all(out == 0, axis=-1)
    tool = np.all(out == GREY, axis=-1)
    assert np.all(np.all(out[d <= 40] == RED, axis=-1) | tool[d <= 40])  # near red kept
    assert np.all(is_bg[(d > 40.5) & ~tool])  # far red removed
    assert tool.sum() == 20 * 20  # the grey tool survives wherever it is
    assert np.all(np.all(img == RED, axis=-1) | np.all(img == GREY, axis=-1))  # input untouched


def test_thresholds_separate_the_renderers_red_from_grey() -> None:
    """Under the sim2d renderer's random looks, scene colours are red and tool colours are not."""
    from sim2d import render

    cfg = PreprocessConfig()
    reds = [render.BOARD, render.PEG_TOP, render.PEG_RIM, render.BLOCK_TOP]
    reds += [render.BLOCK_RAISED, render.BLOCK_EDGE, render.HOLE, render.BOARD_EDGE]
    greys = [render.SHAFT, render.SHAFT_EDGE, render.JAW, render.JAW_EDGE]
    rng = np.random.default_rng(0)
    red_px, grey_px = [], []
    for _ in range(300):
        look = render.Look.sample(rng)
        r = render.Renderer(render.CameraModel(width=16, height=16), look)
        red_px += [r.c(c, shadow=s) for c in reds for s in (False, True)]
        grey_px += [r.c(c) for c in greys]
    red_ok = red_mask(np.array(red_px, np.uint8)[None], cfg).mean()
    grey_bad = red_mask(np.array(grey_px, np.uint8)[None], cfg).mean()
    assert red_ok >= 0.99 and grey_bad == 0.0, (red_ok, grey_bad)


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-100, 260, allow_nan=False),
    st.floats(-100, 220, allow_nan=False),
    st.integers(1, 40),
    st.floats(0, 60),
)
def test_output_pixels_come_from_the_frame_or_background(
    u: float, v: float, size: int, radius: float
) -> None:
    rng = np.random.default_rng(int(u * 7 + v * 13) % 1000)
    img = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    cfg = PreprocessConfig(crop_size=size, radius_px=radius, background=(1, 2, 3))
    out = preprocess(img, (u, v), cfg)
    assert out.shape == (size, size, 3)
    u0, v0 = crop_origin((u, v), size)
    for r in range(0, size, max(1, size // 5)):
        for c in range(0, size, max(1, size // 5)):
            fu, fv = u0 + c, v0 + r
            inside = 0 <= fu < 160 and 0 <= fv < 120
            if not inside:
                assert tuple(out[r, c]) == (1, 2, 3)
            elif tuple(out[r, c]) != tuple(img[fv, fu]):
                # Replaced: only red pixels beyond the radius are.
                assert tuple(out[r, c]) == (1, 2, 3)
                assert red_mask(img[fv : fv + 1, fu : fu + 1], cfg)[0, 0]
                assert np.hypot(fu - u, fv - v) > radius - 1e-3


def test_rejects_bad_frames() -> None:
    cfg = PreprocessConfig(crop_size=8)
    with pytest.raises(ValueError):
        preprocess(np.zeros((10, 10), np.uint8), (5, 5), cfg)
    with pytest.raises(ValueError):
        preprocess(np.zeros((10, 10, 3), np.float32), (5, 5), cfg)
    with pytest.raises(ValueError):
        preprocess(np.zeros((10, 10, 3), np.uint8), (float("nan"), 5), cfg)


def test_fast_enough_for_the_loop() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (544, 832, 3), dtype=np.uint8)
    cfg = PreprocessConfig()
    times = []
    for i in range(200):
        t = time.perf_counter()
        preprocess(img, (400.3 + i % 7, 270.8), cfg)
        times.append(time.perf_counter() - t)
    # Goal < 1 ms; the bound is loose because CI cores are shared.
    assert np.median(times) < 3e-3, np.median(times)


def test_importable_without_torch() -> None:
    code = (
        "import sys; sys.modules['torch'] = None; "
        "import deploy.policy.preprocess as p; import numpy as np; "
        "p.preprocess(np.zeros((20, 20, 3), np.uint8), (10, 10), p.PreprocessConfig(crop_size=8))"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=_repo_root())


def _repo_root() -> str:
    from pathlib import Path

    return str(Path(__file__).resolve().parents[2])
