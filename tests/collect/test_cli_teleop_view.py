"""``ivs-collect`` teleop flags on the dVRK, the one-instrument rule, and ``view``."""

from __future__ import annotations

from pathlib import Path

import pytest
from pictures import picture

import collect.record
from collect.cli import main
from collect.protocol import ProtocolConfig
from collect.record import SimRecordConfig, check_instrument, record_sim


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("view") / "demos"
    cfg = SimRecordConfig(out=out, protocol=ProtocolConfig(reps=1, pegs=(4,), subtasks=("pick",)),
                          progress=False)  # fmt: skip
    record_sim(cfg)
    return out


def test_dvrk_teleop_needs_an_instrument_label(tmp_path: Path, capsys) -> None:
    assert main(["teleop", "--backend", "dvrk", "--out", str(tmp_path / "d")]) == 2
    assert "--instrument" in capsys.readouterr().err


def test_dvrk_teleop_records_with_the_frame_map_of_dvrk_config(tmp_path: Path, monkeypatch) -> None:
    toml = tmp_path / "psm.toml"
    toml.write_text('arm = "PSM2"\norigin_m = [-0.05, 0.02]\naxes = [[1.0, 0.0], [0.0, -1.0]]\n')
    seen = {}
    monkeypatch.setattr(collect.record, "record_teleop", lambda cfg: seen.setdefault("cfg", cfg))
    args = ["teleop", "--backend", "dvrk", "--out", str(tmp_path / "d"), "--instrument", "LND-7",
            "--dvrk-config", str(toml), "--camera", "ros:/zivid/image", "--json", "-"]  # fmt: skip
    assert main(args) == 0
    cfg = seen["cfg"]
    assert cfg.dvrk.instrument == "LND-7" and cfg.camera == "ros:/zivid/image"
    d = cfg.dvrk.dvrk
    assert d.arm == "PSM2" and d.origin_m == (-0.05, 0.02) and d.axes == ((1.0, 0.0), (0.0, -1.0))
    assert d.node_name == "ivs_collect" and d.home_on_connect is False  # the recorder never homes


def test_resuming_with_another_instrument_is_refused(store: Path, capsys) -> None:
    check_instrument(store, "A")  # same instrument: fine
    check_instrument(store, "B", allow_mixed=True)
    with pytest.raises(ValueError, match="instrument A, not 'B'.*--allow-mixed"):
        check_instrument(store, "B")
    assert main(["sim", "--out", str(store), "--instrument", "B", "--reps", "1", "--pegs", "4",
                 "--no-progress"]) == 1  # fmt: skip
    assert "--allow-mixed" in capsys.readouterr().err


@pytest.mark.parametrize("suffix", [".png", ".gif"])
def test_view_draws_an_episode(store: Path, tmp_path: Path, suffix: str, capsys) -> None:
    out = tmp_path / f"sheet{suffix}"
    assert main(["view", str(store), "--episode", "-1", "--out", str(out), "--max-frames", "4",
                 "--tile-px", "64", "-q"]) == 0  # fmt: skip
    picture(out)
    assert "pick peg 4" in capsys.readouterr().out
    assert main(["view", str(store), "--episode", "9", "--out", str(out)]) == 1
    assert "episode 9 out of range" in capsys.readouterr().err


def test_dvrk_dry_run_records_from_the_fake_arm_and_fake_camera(tmp_path: Path) -> None:
    import io

    from collect.operators import ScriptedKeys
    from collect.record import TeleopConfig, record_teleop
    from collect.store import DemoReader

    cfg = TeleopConfig(
        out=tmp_path / "dry", backend="dvrk", instrument="dry-run", camera="fake:64x48",
        protocol=ProtocolConfig(reps=1, pegs=(2,), subtasks=("pick",)), dry_run=True,
        durable=False,
    )  # fmt: skip
    keys = ScriptedKeys(["space", None, None, "enter", "a"])
    s = record_teleop(cfg, keys=keys, out=io.StringIO())
    assert s["session"]["complete"] and s["episodes"] == 1
    r = DemoReader(cfg.out)
    assert r.meta["instrument"] == ["dry-run"] and r.episode(0).data["rgb"].shape[1:] == (48, 64, 3)


def test_dvrk_recorder_reads_a_registration_as_its_camera_map(tmp_path: Path, capsys) -> None:
    import numpy as np

    from collect.record import TeleopConfig, _open_camera
    from deploy.vision.registration import Registration, write_registration

    r2p = np.array([[7.4, -0.1, 48.0], [-0.1, -7.4, 519.0]])
    reg = Registration(r2p, 1.7, 0.23, 20, 80, "2026-01-01T00:00:00+00:00", "dvrk")
    path = write_registration(reg, tmp_path / "registration.toml")
    cfg = TeleopConfig(out=tmp_path / "s", backend="dvrk", instrument="x", camera="fake",
                       camera_config=path)  # fmt: skip
    cam = _open_camera(cfg)
    assert np.allclose(
        cam.world_to_pixel(np.array([10.0, 20.0])), r2p[:, :2] @ [10, 20] + r2p[:, 2]
    )
    args = ["teleop", "--backend", "dvrk", "--instrument", "x", "--out", str(tmp_path / "s"),
            "--camera-config", str(path), "--registration", str(path)]  # fmt: skip
    assert main(args) == 2 and "not both" in capsys.readouterr().err
