"""sim2d reads profiles as regular files only, with a cap, and never blocks on a FIFO; its copy of
the rule agrees with deploy's (sim2d may not import deploy)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from timeboxed import within

from deploy.core.files import MAX_CONFIG_BYTES
from sim2d import load_camera_profile
from sim2d.distribution import load_distribution
from sim2d.files import MAX_PROFILE_BYTES, read_profile_text
from sim2d.profile import ProfileError, load_profile

LOADERS = [load_profile, load_camera_profile, load_distribution]


def test_the_cap_agrees_with_deploys() -> None:
    assert MAX_PROFILE_BYTES == MAX_CONFIG_BYTES


@pytest.mark.parametrize("load", LOADERS, ids=lambda f: f.__name__)
def test_a_fifo_profile_is_refused_without_blocking(tmp_path: Path, load) -> None:
    fifo = tmp_path / "p.toml"
    os.mkfifo(fifo)
    with pytest.raises(ProfileError, match="is a FIFO, not a regular file") as e:
        within(lambda: load(fifo))
    assert str(fifo) in str(e.value)


@pytest.mark.parametrize("load", LOADERS, ids=lambda f: f.__name__)
def test_a_device_or_folder_or_huge_file_is_refused(tmp_path: Path, load) -> None:
    with pytest.raises(ProfileError, match="is a character device, not a regular file"):
        within(lambda: load("/dev/zero"))
    folder = tmp_path / "d.toml"
    folder.mkdir()
    with pytest.raises(ProfileError, match="is a directory, not a regular file"):
        load(folder)
    huge = tmp_path / "huge.toml"
    with open(huge, "wb") as f:
        f.truncate(MAX_PROFILE_BYTES + 1)
    with pytest.raises(ProfileError, match="more than"):
        load(huge)


def test_read_profile_text_reads_a_regular_file(tmp_path: Path) -> None:
    p = tmp_path / "x.toml"
    p.write_text("a = 1\n")
    assert read_profile_text(p) == "a = 1\n"
