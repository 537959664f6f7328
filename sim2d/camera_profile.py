"""Camera profiles: what one real camera mount varies, from a TOML file.

A profile holds the *true* board->pixel mapping of a mount (a few pixels of offset, a small
rotation and a scale error against the nominal ``CameraModel.affine``), the depth sensor's noise
and dropout, and a brightness/contrast change of the picture. The simulator renders through the
true mapping; the policy side only ever sees the nominal one (``SimCamera.affine``) and the judge
keeps the true one (``Judge.camera_affine``). The shipped ``default`` is the nominal mapping
exactly, so its RGB frames are bit-identical to a world made without a camera profile.

A file is refused, with the file and the field named, if a field is missing, unknown, of the
wrong type or out of range. ``sample_camera_profile(seed)`` draws random mounts for evaluation:
a pure function of the seed. See docs/PERCEPTION.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .files import read_profile_text_or, tomllib
from .profile import ProfileError, check_field, table_toml

CAMERA_DIR = Path(__file__).with_name("profiles") / "cameras"


class CameraProfileError(ProfileError):
    """A camera profile file that cannot be used."""


@dataclass(frozen=True)
class CameraProfile:
    """One camera mount. Pixels, degrees, millimetres, fractions."""

    name: str
    description: str
    offset_px: tuple[float, float] = (0.0, 0.0)  # image shift of the true mapping (u, v)
    rotation_deg: float = 0.0  # rotation of the image about its centre (image axes, u to v)
    scale: float = 1.0  # true px/mm over nominal px/mm
    depth_sigma_mm: float = 0.3  # std of the per-pixel height noise
    depth_dropout: float = 0.02  # fraction of pixels without a depth return (NaN)
    edge_dropout: float = 0.5  # chance that a pixel on a height step has no return
    brightness: float = 1.0  # multiplies the episode's light gain
    contrast: float = 1.0  # multiplies the episode's contrast

    def is_nominal_mapping(self) -> bool:
        return self.offset_px == (0.0, 0.0) and self.rotation_deg == 0.0 and self.scale == 1.0

    def true_affine(self, nominal: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """The true 2x3 board(mm)->pixel mapping: the nominal one turned by ``rotation_deg`` and
        scaled about the image centre, then shifted by ``offset_px``. ``size`` = (width, height).
        The nominal mapping itself (a copy) when this mount has no mapping error."""
        if self.is_nominal_mapping():
            return np.array(nominal, dtype=float).copy()
        c = np.array([size[0] / 2.0, size[1] / 2.0])
        t = math.radians(self.rotation_deg)
        m = self.scale * np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
        lin = m @ nominal[:, :2]
        off = m @ (nominal[:, 2] - c) + c + np.asarray(self.offset_px)
        return np.column_stack([lin, off])

    def to_toml(self) -> str:
        return table_toml(self, "camera")


# field -> (kind, low, high)
_SPEC: dict[str, tuple[str, float, float]] = {
    "name": ("str", 0, 0),
    "description": ("str", 0, 0),
    "offset_px": ("vec2", -20.0, 20.0),
    "rotation_deg": ("float", -5.0, 5.0),
    "scale": ("float", 0.9, 1.1),
    "depth_sigma_mm": ("float", 0.0, 3.0),
    "depth_dropout": ("float", 0.0, 0.5),
    "edge_dropout": ("float", 0.0, 1.0),
    "brightness": ("float", 0.5, 1.5),
    "contrast": ("float", 0.5, 1.5),
}
_REQUIRED = {"name", "description"}


def _check(path: str, key: str, value: object) -> object:
    return check_field(f"{path}: [camera].{key}", _SPEC[key], value, CameraProfileError)


def parse_camera_profile(text: str, path: str = "<string>") -> CameraProfile:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise CameraProfileError(f"{path}: not valid TOML: {e}") from None
    if set(doc) != {"camera"} or not isinstance(doc["camera"], dict):
        raise CameraProfileError(f"{path}: expected exactly one [camera] table")
    table = doc["camera"]
    unknown = sorted(set(table) - set(_SPEC))
    if unknown:
        raise CameraProfileError(
            f"{path}: [camera].{unknown[0]} is not a known field (known: {', '.join(_SPEC)})"
        )
    missing = sorted(_REQUIRED - set(table))
    if missing:
        raise CameraProfileError(f"{path}: [camera].{missing[0]} is missing")
    return CameraProfile(**{k: _check(path, k, v) for k, v in table.items()})


def shipped_camera_profiles() -> list[str]:
    return sorted(p.stem for p in CAMERA_DIR.glob("*.toml"))


def load_camera_profile(name_or_path: str | Path | CameraProfile | None) -> CameraProfile:
    """A shipped camera profile by name (``None`` = ``default``), or any TOML file by path."""
    if isinstance(name_or_path, CameraProfile):
        return name_or_path
    if name_or_path is None:
        name_or_path = "default"
    p = Path(name_or_path)
    if p.suffix != ".toml" and not p.exists():
        p = CAMERA_DIR / f"{name_or_path}.toml"
        if not p.exists():
            raise CameraProfileError(
                f"unknown camera profile {name_or_path!r} "
                f"(shipped: {', '.join(shipped_camera_profiles())}; or give a .toml path)"
            )
    text = read_profile_text_or(p, CameraProfileError, "camera profile")
    return parse_camera_profile(text, str(p))


def sample_camera_profile(seed: int, index: int = 0) -> CameraProfile:
    """A random mount for evaluation: offset up to 6 px, rotation up to 3 deg, scale within
    +-3 %, depth noise 0.2-0.8 mm, dropout 1-8 %, brightness and contrast within +-15 %.
    A pure function of (seed, index)."""
    r = np.random.default_rng([int(seed), int(index), 0xCA3])
    return CameraProfile(
        name=f"drawn-{seed}-{index}",
        description=f"random mount drawn from seed {seed}, index {index}",
        offset_px=(float(r.uniform(-6, 6)), float(r.uniform(-6, 6))),
        rotation_deg=float(r.uniform(-3, 3)),
        scale=float(r.uniform(0.97, 1.03)),
        depth_sigma_mm=float(r.uniform(0.2, 0.8)),
        depth_dropout=float(r.uniform(0.01, 0.08)),
        edge_dropout=float(r.uniform(0.2, 0.8)),
        brightness=float(r.uniform(0.85, 1.15)),
        contrast=float(r.uniform(0.85, 1.15)),
    )
