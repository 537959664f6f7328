"""The documented layout, read with plain zarr calls and nothing of ours (docs/FORMAT.md)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import zarr

from collect.store import DemoReader, DemoWriter
from collect.synthetic import store_attrs


def minimal_reader(path: Path) -> list[dict]:
    """An independent reader written from FORMAT.md: zarr.open_group and slicing only."""
    root = zarr.open_group(str(path), mode="r")
    assert root.attrs["layout"] == "ivs-demo" and root.attrs["version"] == 2
    ends = root["meta/episode_ends"][:]
    meta_keys = [k for k in root["meta"].array_keys() if k != "episode_ends"]
    meta = {k: root["meta"][k][: len(ends)] for k in meta_keys}
    data = {k: root["data"][k] for k in root["data"].array_keys()}
    episodes, start = [], 0
    for i, end in enumerate(ends):
        episodes.append(
            {
                "meta": {k: v[i] for k, v in meta.items()},
                "data": {k: a[start:end] for k, a in data.items()},
            }
        )
        start = int(end)
    return episodes


def test_plain_zarr_reads_what_we_wrote(tmp_path: Path, add_synthetic_episodes) -> None:
    path = tmp_path / "demos"
    with DemoWriter.open(path, attrs=store_attrs(10, 8), durable=False) as w:
        add_synthetic_episodes(w, 4, 8, 10)
        # A writer holding the store open must not confuse plain readers.
        episodes = minimal_reader(path)
    # Format 2 on disk: readable by zarr 2 as well as zarr 3; numcodecs Blosc compressors.
    assert (path / ".zgroup").exists() and not (path / "zarr.json").exists()
    zarray = json.loads((path / "data" / "rgb" / ".zarray").read_text())
    assert zarray["zarr_format"] == 2 and zarray["compressor"]["id"] == "blosc"
    assert zarray["chunks"] == [1, 8, 10, 3]
    ends = json.loads((path / "meta" / "episode_ends" / ".zarray").read_text())
    assert ends["dtype"] == "<i8"

    ours = DemoReader(path)
    assert len(episodes) == len(ours) == 4
    for i, ep in enumerate(episodes):
        mine = ours.episode(i)
        assert set(ep["data"]) == set(mine.data)
        for key in ep["data"]:
            np.testing.assert_array_equal(ep["data"][key], mine.data[key])
        assert str(ep["meta"]["subtask"]) == mine.meta["subtask"]
        assert int(ep["meta"]["peg"]) == mine.meta["peg"]
        assert str(ep["meta"]["digest"]) == mine.meta["digest"]
        np.testing.assert_allclose(ep["meta"]["peg_px"], mine.meta["peg_px"])
    assert ep["data"]["rgb"].dtype == np.uint8 and ep["data"]["rgb"].shape[1:] == (8, 10, 3)
    assert ep["data"]["encoder_xy"].dtype == np.float32
