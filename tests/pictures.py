"""``picture``: a written picture decodes, has the size asked for, and shows something (it is not
one flat colour): more than a file's magic bytes or its size can say."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def picture(path: Path, min_side: int = 48, shape: tuple[int, int] | None = None) -> np.ndarray:
    """The decoded picture (H, W, 3; a GIF's first frame); asserts it is a real one."""
    path = Path(path)
    if path.suffix.lower() == ".gif":
        import imageio.v3 as iio

        img = np.asarray(iio.imread(path, index=0))[..., :3]
    else:
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        assert img is not None, f"{path}: not an image OpenCV can decode"
    assert img.ndim == 3 and min(img.shape[:2]) >= min_side, (path, img.shape)
    if shape is not None:
        assert img.shape[:2] == shape, (path, img.shape, shape)
    colours = len(np.unique(img.reshape(-1, img.shape[-1]), axis=0))
    assert float(img.std()) > 5.0 and colours > 16, f"{path}: a flat picture ({colours} colours)"
    return img
