"""Instrument profiles: every cable parameter of one simulated instrument, from a TOML file.

A profile is refused, with an error naming the file and the field, if a field is missing,
unknown, of the wrong type or out of range. Shipped profiles live in ``sim2d/profiles``; any
path is accepted wherever a name is.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

from .files import read_profile_text_or, tomllib

PROFILE_DIR = Path(__file__).with_name("profiles")


class ProfileError(ValueError):
    """A profile file that cannot be used."""


@dataclass(frozen=True)
class InstrumentProfile:
    """Cable effects of one instrument. Millimetres, radians, fractions."""

    name: str
    description: str
    dead_band_mm: float  # radius r of the backlash play operator at the tool tip
    friction_lag_mm: float  # Coulomb friction / cable stiffness: extra lag F/k along the motion
    cable_stiffness: float  # spring constant k of the tip on the node (1/s^2 per unit tip mass)
    static_offset_mm: tuple[float, float]  # fixed offset of the tip in the base frame
    roll_offset_mm: float  # length of an offset that turns with the tool's roll
    roll_offset_phase_deg: float  # direction of that offset at roll 0, from the jaw axis
    stretch: float  # gain error of the cables: tip = ref + (1 + stretch) (cmd - ref)
    stretch_ref_mm: tuple[float, float]  # point about which the gain acts (arm's base projection)
    noise_mm: float  # std of the per-move random error for a move of >= noise_len_mm
    noise_len_mm: float  # moves shorter than this get proportionally less noise
    # Optional (defaults reproduce the older isotropic, unrotated profiles):
    lag_axis_deg: float = 0.0  # board-frame direction along which the dead band and lag act fully
    lag_cross_ratio: float = 1.0  # their strength across that axis (1 = isotropic)
    skew_deg: float = 0.0  # rotation of the workspace about stretch_ref (base registration error)

    def scaled(self, factor: float, name: str | None = None) -> InstrumentProfile:
        """All cable effects multiplied by ``factor`` (stiffness and reference point kept)."""
        return dataclasses.replace(
            self,
            name=name or f"{self.name}x{factor:g}",
            description=f"{self.description} (cable effects x{factor:g})",
            dead_band_mm=self.dead_band_mm * factor,
            friction_lag_mm=self.friction_lag_mm * factor,
            static_offset_mm=(self.static_offset_mm[0] * factor, self.static_offset_mm[1] * factor),
            roll_offset_mm=self.roll_offset_mm * factor,
            stretch=self.stretch * factor,
            skew_deg=self.skew_deg * factor,
            noise_mm=self.noise_mm * factor,
        )

    def to_toml(self) -> str:
        return table_toml(self, "instrument")


def table_toml(obj: object, table: str) -> str:
    """A flat dataclass of strings, numbers and pairs as one TOML ``[table]``."""
    lines = [f"[{table}]"]
    for f in dataclasses.fields(obj):  # type: ignore[arg-type]
        v = getattr(obj, f.name)
        if isinstance(v, str):
            lines.append(f'{f.name} = "{v}"')
        elif isinstance(v, tuple):
            lines.append(f"{f.name} = [{v[0]!r}, {v[1]!r}]")
        else:
            lines.append(f"{f.name} = {v!r}")
    return "\n".join(lines) + "\n"


# field -> (kind, low, high). kind: "str", "float", "vec2".
_SPEC: dict[str, tuple[str, float, float]] = {
    "name": ("str", 0, 0),
    "description": ("str", 0, 0),
    "dead_band_mm": ("float", 0.0, 5.0),
    "friction_lag_mm": ("float", 0.0, 5.0),
    "cable_stiffness": ("float", 100.0, 20000.0),
    "static_offset_mm": ("vec2", -10.0, 10.0),
    "roll_offset_mm": ("float", 0.0, 10.0),
    "roll_offset_phase_deg": ("float", -360.0, 360.0),
    "stretch": ("float", -0.2, 0.2),
    "stretch_ref_mm": ("vec2", -500.0, 500.0),
    "noise_mm": ("float", 0.0, 5.0),
    "noise_len_mm": ("float", 0.1, 200.0),
    "lag_axis_deg": ("float", -180.0, 180.0),
    "lag_cross_ratio": ("float", 0.05, 1.0),
    "skew_deg": ("float", -10.0, 10.0),
}
# Fields a profile may leave out: those with a default in the dataclass.
_OPTIONAL = {
    f.name for f in dataclasses.fields(InstrumentProfile) if f.default is not dataclasses.MISSING
}


def _check(path: str, key: str, value: object) -> object:
    return check_field(f"{path}: [instrument].{key}", _SPEC[key], value, ProfileError)


def check_field(
    where: str, spec: tuple[str, float, float], value: object, error: type[Exception]
) -> object:
    """``value`` checked against ``spec`` = (kind, low, high), kind "str", "float" or "vec2";
    raises ``error`` with ``where`` (file and field) in its message."""
    kind, lo, hi = spec
    if kind == "str":
        if not isinstance(value, str):
            raise error(f"{where} must be a string, got {type(value).__name__}")
        return value
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise error(f"{where} must be a number, got {value!r}")
        v = float(value)
        if not math.isfinite(v) or not lo <= v <= hi:
            raise error(f"{where} = {v} is out of range [{lo}, {hi}]")
        return v
    if (
        not isinstance(value, list)
        or len(value) != 2
        or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in value)
    ):
        raise error(f"{where} must be a list of two numbers, got {value!r}")
    v2 = (float(value[0]), float(value[1]))
    if not all(math.isfinite(x) and lo <= x <= hi for x in v2):
        raise error(f"{where} = {list(v2)} is out of range [{lo}, {hi}] per component")
    return v2


def parse_profile(text: str, path: str = "<string>") -> InstrumentProfile:
    """Parse and validate profile TOML text."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ProfileError(f"{path}: not valid TOML: {e}") from e
    unknown_tables = set(doc) - {"instrument"}
    if unknown_tables:
        raise ProfileError(
            f"{path}: unknown table(s) {sorted(unknown_tables)}; expected [instrument]"
        )
    table = doc.get("instrument")
    if not isinstance(table, dict):
        raise ProfileError(f"{path}: missing [instrument] table")
    unknown = set(table) - set(_SPEC)
    if unknown:
        raise ProfileError(f"{path}: unknown field(s) {sorted(unknown)} in [instrument]")
    missing = [k for k in _SPEC if k not in table and k not in _OPTIONAL]
    if missing:
        raise ProfileError(f"{path}: missing field(s) {missing} in [instrument]")
    values = {k: _check(path, k, table[k]) for k in _SPEC if k in table}
    return InstrumentProfile(**values)  # type: ignore[arg-type]


def shipped_profiles() -> list[str]:
    return sorted(p.stem for p in PROFILE_DIR.glob("*.toml"))


def load_profile(name_or_path: str | Path | InstrumentProfile) -> InstrumentProfile:
    """A shipped profile by name (``A``, ``B``, ``C``, ``ideal``) or any TOML file by path."""
    if isinstance(name_or_path, InstrumentProfile):
        return name_or_path
    s = str(name_or_path)
    shipped = PROFILE_DIR / f"{s}.toml"
    path = shipped if ("/" not in s and not s.endswith(".toml") and shipped.exists()) else Path(s)
    if not path.exists():
        raise ProfileError(
            f"no instrument profile {s!r}: not a shipped name ({', '.join(shipped_profiles())}) "
            "and no such file"
        )
    text = read_profile_text_or(path, ProfileError, "instrument profile")
    return parse_profile(text, str(path))
