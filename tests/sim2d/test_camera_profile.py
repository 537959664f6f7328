"""Camera profiles and the height image; the default profile keeps today's RGB frames exactly."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from sim2d import (
    CameraProfileError,
    PegWorld,
    Pose,
    load_camera_profile,
    sample_camera_profile,
    shipped_camera_profiles,
)
from sim2d import geometry as g
from sim2d.camera_profile import parse_camera_profile

# sha256 of three frames per seed, recorded on the commit before camera profiles existed
# (0b30c89). Every seed's meaning and the CI regression model depend on these staying put.
RGB_DIGESTS = {
    ("A", 0): "a7dddc13dad3e6bd024ef9eaacc039bbc99f0ec43f376e9557079d275b4e4e59",
    ("B", 123): "c13939166c994fb36d2105430eafa98a352f0c779fb9cc0ab7197b038a77e8a1",
    ("C", 4242): "16b8592b6fc5a311a4d3d29bed5f1e7e269c900ddee71ae3cd8ea759306678c5",
}


def _digest(world: PegWorld) -> str:
    h = hashlib.sha256()
    h.update(world.camera.read().rgb.tobytes())
    world.robot.move_to(Pose(41.7, 20.0, 0.4))
    world.clock.sleep(1.3)
    h.update(world.camera.read().rgb.tobytes())
    world.stage.teleport_tool(Pose(41.7, 31.5, 0.3), down=True)
    world.stage.put_in_jaws(4, (0.3, -0.2), wall=1)
    world.robot.set_height(False)
    world.clock.sleep(0.2)
    h.update(world.camera.read().rgb.tobytes())
    return h.hexdigest()


@pytest.mark.parametrize(("inst", "seed"), sorted(RGB_DIGESTS))
def test_default_profile_keeps_rgb_bit_identical(inst: str, seed: int) -> None:
    assert _digest(PegWorld(inst, seed=seed)) == RGB_DIGESTS[(inst, seed)]
    with_depth = PegWorld(inst, seed=seed, camera="default", depth=True)
    assert _digest(with_depth) == RGB_DIGESTS[(inst, seed)]


def test_frames_carry_height_only_when_asked() -> None:
    assert PegWorld("A", seed=1).camera.read().height is None
    f = PegWorld("A", seed=1, depth=True).camera.read()
    assert f.height.shape == f.rgb.shape[:2] and f.height.dtype == np.float32


@pytest.mark.parametrize("name", ["default", "mount_left", "noisy_depth"])
def test_height_image_through_the_true_mapping(name: str) -> None:
    w = PegWorld("A", seed=5, camera=name, depth=True)
    prof = load_camera_profile(name)
    h = w.render_height()
    a = w.judge.camera_affine()
    uv = np.round(g.PEGS_MM @ a[:, :2].T + a[:, 2]).astype(int)
    tops = h[uv[:, 1], uv[:, 0]]
    ok = np.isfinite(tops)
    assert ok.sum() >= 9 and np.allclose(tops[ok], g.PEG_HEIGHT_MM, atol=5 * prof.depth_sigma_mm)
    b = w.judge.blocks()[0]  # a point on a wall, halfway between hole and corner
    corner = g.block_vertices(b.x, b.y, b.yaw)[0]
    p = 0.5 * (np.array([b.x, b.y]) + corner) + 0.1 * (corner - np.array([b.x, b.y]))
    u, v = np.round(p @ a[:, :2].T + a[:, 2]).astype(int)
    patch = h[v - 1 : v + 2, u - 1 : u + 2]
    assert np.nanmedian(patch) == pytest.approx(g.BLOCK_HEIGHT_MM, abs=3 * prof.depth_sigma_mm)
    board = h[h.shape[0] // 2 - 20 : h.shape[0] // 2 + 20, -200:-160]  # empty board, right half
    assert abs(np.nanmean(board)) < 0.2
    holes = np.isnan(h).mean()  # random dropout plus dropout on height steps
    assert prof.depth_dropout - 0.01 < holes < prof.depth_dropout + 0.06
    nominal = w.camera.affine
    if name == "default":
        np.testing.assert_allclose(a[:, :2], nominal[:, :2])
    else:
        assert np.abs(a[:, :2] - nominal[:, :2]).max() > 0.05  # the policy's mapping is off


def test_mount_moves_the_picture_against_the_nominal_mapping() -> None:
    w0, w1 = PegWorld("A", seed=2), PegWorld("A", seed=2, camera="mount_right")
    assert not np.array_equal(w0.render(), w1.render())
    np.testing.assert_array_equal(w0.camera.affine, w1.camera.affine)


def test_shipped_and_drawn_profiles_load_and_round_trip() -> None:
    names = shipped_camera_profiles()
    assert "default" in names and len(names) >= 4
    default = load_camera_profile(None)
    assert default.is_nominal_mapping() and default.brightness == default.contrast == 1.0
    for name in names:
        p = load_camera_profile(name)
        assert parse_camera_profile(p.to_toml(), name) == p
    a, b = sample_camera_profile(7), sample_camera_profile(7)
    assert a == b and a != sample_camera_profile(8)
    assert parse_camera_profile(a.to_toml()) == a  # drawn mounts are valid profiles
    assert abs(a.rotation_deg) <= 3 and abs(a.scale - 1) <= 0.03


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ('name = "x"\ndescription = "y"\nrotation_deg = 9.0', "rotation_deg"),
        ('name = "x"\ndescription = "y"\nscale = "big"', "scale"),
        ('name = "x"\ndescription = "y"\nzoom = 1.0', "zoom"),
        ('description = "y"', "name"),
        ('name = "x"\ndescription = "y"\noffset_px = [1.0]', "offset_px"),
    ],
)
def test_bad_profiles_are_refused_naming_file_and_field(tmp_path, body: str, field: str) -> None:
    p = tmp_path / "cam.toml"
    p.write_text("[camera]\n" + body + "\n")
    with pytest.raises(CameraProfileError) as e:
        load_camera_profile(p)
    assert str(p) in str(e.value) and field in str(e.value)
    with pytest.raises(CameraProfileError, match="unknown camera profile"):
        load_camera_profile("no_such_mount")
