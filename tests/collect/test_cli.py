"""``ivs-collect info`` and ``verify`` through the real entry point."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from collect.cli import main


@pytest.fixture
def store(tmp_path: Path, make_synthetic_store) -> Path:
    return make_synthetic_store(tmp_path / "demos", 4, 6, 8)


def test_info_json(store: Path, capsys) -> None:
    assert main(["info", str(store), "--json", "-"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["episodes"] == 4 and s["episodes_per_subtask"] == {"pick": 2, "place": 2}
    assert s["episodes_per_peg"] == {"0": {"pick": 1, "place": 1}, "1": {"pick": 1, "place": 1}}
    assert sum(s["frames_per_subtask"].values()) == s["frames"] > 0
    assert s["size_bytes"] > 0 and len(s["fingerprint"]) == 32
    assert s["arrays"]["rgb"]["chunks"] == [1, 6, 8, 3]


def test_info_text(store: Path, capsys) -> None:
    assert main(["info", str(store)]) == 0
    out = capsys.readouterr().out
    assert "episodes 4" in out and "pick :    2 episodes" in out and "fingerprint" in out


def test_verify_ok_and_damaged(store: Path, capsys) -> None:
    assert main(["verify", str(store)]) == 0
    assert "ok:" in capsys.readouterr().out
    (store / "data" / "rgb" / "2.0.0.0").unlink()
    assert main(["verify", str(store)]) == 1
    err = capsys.readouterr().err
    assert "truncated array: data/rgb is missing 1 chunk file(s)" in err and "problem(s)" in err
    assert main(["info", str(store)]) == 1
    assert "error:" in capsys.readouterr().err


def test_verify_missing_store(tmp_path: Path, capsys) -> None:
    assert main(["verify", str(tmp_path / "nope")]) == 1
    assert "no such demo store" in capsys.readouterr().err


def test_without_zarr_the_recorder_says_why_in_one_line() -> None:
    """ROS 2 Humble's Python is 3.10, where zarr 3 does not install: ivs-collect must say so."""
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['zarr'] = None\n"  # an import of zarr now fails as if absent
        "from collect.cli import main; sys.exit(main(['info', 'x']))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "needs zarr" in lines[0] and "Python >= 3.11" in lines[0], r.stderr
