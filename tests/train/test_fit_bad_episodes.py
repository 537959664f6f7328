"""fit never trains on an episode the store's reader refuses: it stops naming it, or leaves it out."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zarr

from collect.schema import EpisodeError
from collect.store import DemoReader
from deploy.policy.preprocess import PreprocessConfig
from train.dataset import load_demos
from train.fit import FitConfig, fit
from train.model import ModelConfig
from train.tiny_store import write_tiny_store

REPO = Path(__file__).resolve().parents[2]
PRE = PreprocessConfig(crop_size=32, radius_px=12.0)
MODEL = ModelConfig(members=2, crop_size=32, channels=(4, 8), first_stride=1, hidden=16)


@pytest.fixture(scope="module")
def template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_store(tmp_path_factory.mktemp("demos") / "tiny", episodes=8)


@pytest.fixture
def store(tmp_path: Path, template: Path) -> Path:
    return Path(shutil.copytree(template, tmp_path / "tiny"))


def _truncate_a_frame_of(store: Path, episode: int) -> None:
    frame = DemoReader(store).episode_slice(episode).start
    chunk = store / "data" / "rgb" / f"{frame}.0.0.0"
    chunk.write_bytes(chunk.read_bytes()[:50])


def _set_peg(store: Path, episode: int, peg: int) -> None:
    zarr.open_array(str(store / "meta" / "peg"), mode="r+", zarr_format=2)[episode] = peg


def test_load_refuses_a_bad_episode_by_index_and_reason(store: Path) -> None:
    _set_peg(store, 5, 99)
    with pytest.raises(EpisodeError, match=r"episode 5: bad meta row: 'peg'.*got 99") as e:
        load_demos(store, PRE, progress=False)
    assert e.value.index == 5 and "--skip-bad-episodes" in str(e.value)


def test_load_leaves_bad_episodes_out_when_asked(store: Path) -> None:
    _set_peg(store, 5, -5)
    _truncate_a_frame_of(store, 2)
    data = load_demos(store, PRE, progress=False, skip_bad=True)
    used = [e["store_index"] for e in data.episodes]
    assert used == [0, 1, 3, 4, 6, 7]
    assert [b["store_index"] for b in data.bad_episodes] == [2, 5]
    assert "Blosc header" in data.bad_episodes[0]["reason"]


def test_fit_records_the_episodes_it_left_out(store: Path, tmp_path: Path) -> None:
    _set_peg(store, 3, 99)
    cfg = FitConfig(
        data=str(store), out=str(tmp_path / "run"), model=MODEL, preprocess=PRE, epochs=1,
        batch_size=8, max_steps_per_epoch=1, progress=False, skip_bad_episodes=True,
    )  # fmt: skip
    fit(cfg)
    split = json.loads((tmp_path / "run" / "split.json").read_text())
    assert [b["store_index"] for b in split["bad_episodes"]] == [3]
    used = set(split["val"]).union(*split["members"])
    assert 3 not in used


def test_cli_fit_on_a_truncated_chunk_exits_cleanly_naming_the_episode(
    store: Path, tmp_path: Path
) -> None:
    _truncate_a_frame_of(store, 4)
    cmd = [sys.executable, "-m", "train.cli", "fit", "--data", str(store)]
    cmd += ["--out", str(tmp_path / "run"), "--crop-size", "32", "--radius-px", "12"]
    cmd += ["--channels", "4,8", "--hidden", "16", "--epochs", "1", "--max-steps", "1"]
    cmd += ["--no-progress"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=300)
    assert res.returncode == 1, (res.returncode, res.stderr[-2000:])  # a runtime error
    assert "episode 4: data/rgb frames" in res.stderr and "Blosc header" in res.stderr
    assert "Traceback" not in res.stderr
