"""The robot PC's other files: the registration and the camera config are checked field by
field (errors name the file and the field), and a FIFO, a directory or a device given as either
is refused at once (docs/DEPLOY.md, sections 4 and 7)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from refusals import refused_at_once, refused_naming, refuses_field

from deploy.vision.camera import CameraConfig, load_camera_config
from deploy.vision.registration import (
    Registration,
    RegistrationError,
    load_registration,
    registration_toml,
)

R2P = np.array([[7.39, -0.09, 48.2], [-0.10, -7.38, 518.8]])
B2P = np.array([[7.26, -0.38, 57.1], [-0.38, -7.26, 519.3]])
B2R = np.array([[0.983, -0.039, 1.19], [0.038, 0.985, -0.08]])
ROT = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def good_registration(three_d: bool = True) -> Registration:
    return Registration(
        robot_to_px=R2P, rms_px=1.7, rms_mm=0.23, points=20, samples=80,
        date="2026-12-15T09:15:25+00:00", backend="sim", board_to_px=B2P,
        board_residual_mm=0.02, board_to_robot=B2R,
        camera_to_robot=(ROT, np.array([50.0, 30.0, 400.0])) if three_d else None,
        rms_3d_mm=0.08 if three_d else None, notes="test",
    )  # fmt: skip


def with_line(text: str, key: str, value: str | None) -> str:
    """The registration TOML with ``key = value`` replaced (added if absent; dropped if None)."""
    lines = [ln for ln in text.splitlines() if not ln.startswith(f"{key} =")]
    if value is not None:
        lines.insert(2, f"{key} = {value}")
    return "\n".join(lines) + "\n"


def test_a_written_registration_loads_back(tmp_path: Path) -> None:
    p = tmp_path / "registration.toml"
    p.write_text(registration_toml(good_registration()))
    reg = load_registration(p)
    np.testing.assert_allclose(reg.robot_to_px, R2P)
    np.testing.assert_allclose(reg.camera_to_robot[1], [50.0, 30.0, 400.0])
    assert reg.rms_3d_mm == 0.08 and reg.board_residual_mm == 0.02 and reg.points == 20
    p.write_text(registration_toml(good_registration(three_d=False)))
    assert load_registration(p).camera_to_robot is None
    assert load_camera_config(p).affine == tuple(tuple(r) for r in R2P.tolist())


BAD_REGISTRATIONS = [
    ("version", "true"),
    ("version", "1.0"),
    ("version", '"1"'),
    ("board_to_px", "[[1.0, 2.0, 0.0], [2.0, 4.0, 0.0]]"),  # singular
    ("board_to_px", "[[nan, 0.0, 0.0], [0.0, 7.0, 0.0]]"),
    ("board_to_robot", "[[1.0, 1.0, 0.0], [1.0, 1.0, 0.0]]"),  # singular
    ("board_to_robot", "[[100.0, 0.0, 0.0], [0.0, 100.0, 0.0]]"),  # mm to mm at scale 100
    ("board_to_robot", "[[1.0, 0.0], [0.0, 1.0]]"),  # wrong shape
    ("robot_to_px", "[[1e300, 0.0, 0.0], [0.0, 1e300, 0.0]]"),
    ("robot_to_px", '[["7.4", 0.0, 0.0], [0.0, 7.4, 0.0]]'),
    ("robot_to_px", "[[true, 0.0, 0.0], [0.0, 7.4, 0.0]]"),
    ("rms_3d_mm", "nan"),
    ("rms_3d_mm", "inf"),
    ("rms_3d_mm", "-1.0"),
    ("rms_3d_mm", '"small"'),
    ("board_residual_mm", "nan"),
    ("board_residual_mm", "-inf"),
    ("board_residual_mm", "-0.5"),
    ("board_residual_mm", '"abc"'),
    ("board_residual_mm", None),  # the board group is incomplete
    ("rms_px", "true"),
    ("rms_mm", "nan"),
    ("points", "true"),
    ("samples", "1e3"),
    ("date", "5"),
    ("backend", "[1, 2]"),
    ("notes", "3"),
    ("zoom", "2"),  # unknown field
    ("camera_to_robot_translation_mm", "[nan, 0.0, 0.0]"),
    ("camera_to_robot_translation_mm", "[1.0, 2.0]"),
    ("camera_to_robot_rotation", "[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 2.0]]"),
]


@pytest.mark.parametrize(("field", "value"), BAD_REGISTRATIONS)
def test_load_registration_refuses_bad_fields(tmp_path: Path, field: str, value) -> None:
    p = tmp_path / "registration.toml"
    p.write_text(with_line(registration_toml(good_registration()), field, value))
    refused_naming(load_registration, p, field, RegistrationError)


def test_load_registration_refuses_other_tables_and_shapes(tmp_path: Path) -> None:
    p = tmp_path / "registration.toml"
    p.write_text(registration_toml(good_registration()) + "[extra]\nx = 1\n")
    with pytest.raises(RegistrationError, match=r"registration.toml: .*\['extra'\]"):
        load_registration(p)
    p.write_text("registration = 3\n")
    with pytest.raises(RegistrationError, match=r"registration.toml: .*\[registration\]"):
        load_registration(p)
    p.write_bytes(b"\xff\xfe[registration]\n")
    with pytest.raises(RegistrationError, match="registration.toml"):
        load_registration(p)


def _special(tmp_path: Path, kind: str, name: str) -> Path:
    if kind == "devzero":
        return Path("/dev/zero")
    path = tmp_path / name
    os.mkfifo(path) if kind == "fifo" else path.mkdir()
    return path


@pytest.mark.parametrize("kind", ["fifo", "dir", "devzero"])
def test_registration_and_camera_config_refuse_fifo_dir_and_devices(
    tmp_path: Path, kind: str
) -> None:
    path = _special(tmp_path, kind, "registration.toml")
    e = refused_at_once(load_registration, path)
    assert isinstance(e, RegistrationError) and str(path) in str(e) and "\n" not in str(e)
    path = _special(tmp_path, kind, "camera.json")
    e = refused_at_once(load_camera_config, path)
    assert str(path) in str(e) and "\n" not in str(e)


BAD_CAMERA = [
    ("affine", '[["7.5", 0.0, 0.0], [0.0, 7.5, 0.0]]'),
    ("affine", "[[true, 0.0, 0.0], [0.0, 7.5, 0.0]]"),
    ("affine", "[[1e300, 0.0, 0.0], [0.0, 1e300, 0.0]]"),
    ("affine", "[[nan, 0.0, 0.0], [0.0, 7.5, 0.0]]"),
    ("affine", "[[7.5, 0.0, 0.0]]"),
    ("fps", "true"),
    ("fps", "inf"),
    ("fps", "1e9"),
    ("fps", '"30"'),
    ("max_wait_s", "1e9"),
    ("max_wait_s", "nan"),
    ("width", "1000000000"),
    ("width", "640.0"),
    ("height", "true"),
    ("zoom", "2"),
]


@pytest.mark.parametrize(("field", "value"), BAD_CAMERA)
def test_camera_config_refuses_bad_fields(tmp_path: Path, field: str, value: str) -> None:
    refuses_field(load_camera_config, tmp_path / "camera.toml", field, value)


def test_camera_config_json_errors_name_the_file(tmp_path: Path) -> None:
    p = tmp_path / "camera.json"
    for text in ("{not json", "[1, 2]", '{"affine": [[NaN, 0, 0], [0, 7.5, 0]]}'):
        p.write_text(text)
        with pytest.raises(ValueError, match=r"camera.json") as e:
            load_camera_config(p)
        assert "\n" not in str(e.value)
    p.write_text('{"affine": [[7.4, 0.3, 12.0], [-0.2, 7.6, 40.0]], "fps": 30}')
    cfg = load_camera_config(p)
    assert cfg.fps == 30.0 and isinstance(cfg.fps, float)
    with pytest.raises(ValueError, match="CameraConfig.fps"):
        CameraConfig(fps=True)


def test_build_hardware_reads_the_registration_as_a_registration(tmp_path: Path) -> None:
    from deploy.rig.hardware import HardwareConfig, build_hardware

    cam = tmp_path / "camera.toml"
    cam.write_text("affine = [[7.4, 0.3, 12.0], [-0.2, 7.6, 40.0]]\n")
    with pytest.raises(RegistrationError, match=r"camera.toml: .*\[registration\]"):
        build_hardware(HardwareConfig(camera="fake", registration=cam))
    reg = tmp_path / "registration.toml"
    reg.write_text(registration_toml(good_registration()))
    _, camera = build_hardware(HardwareConfig(camera="fake", registration=reg))
    np.testing.assert_allclose(np.asarray(camera.cfg.affine), R2P)
    with pytest.raises(ValueError, match="DvrkConfig.arm"):
        build_hardware(HardwareConfig(camera="fake", arm="PSM1; rm -rf"))
