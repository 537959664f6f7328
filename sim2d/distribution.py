"""Instrument distributions: a TOML file that describes a family of instruments, and its draws.

A distribution gives every field of an instrument profile either a fixed value or a rule, and a
draw is an ordinary :class:`~sim2d.profile.InstrumentProfile`, validated like a file on disk.
Draws are a pure function of (file, seed, index), so a table of results can name its instruments
by seed and index and anyone can draw them again::

    [distribution]
    name = "lnd"                      # draws are called lnd-<seed>-<index>
    description = "large needle drivers at 1-2x the shipped magnitudes, any direction"
    scale = { uniform = [1.0, 2.0] }  # optional: every cable effect x this, one factor per draw

    [fields]                          # every profile field except name and description
    dead_band_mm = { uniform = [0.24, 1.40] }
    stretch = { signed = [0.0135, 0.0432] }      # magnitude uniform, sign a coin flip
    static_offset_mm = { polar = { magnitude = [1.6, 2.8], direction_deg = [0, 360] } }
    lag_axis_deg = { uniform = [-90, 90] }
    cable_stiffness = 2500.0                     # a number (or a [x, y] pair) is fixed

Rules: ``uniform = [lo, hi]``, ``loguniform = [lo, hi]`` (lo > 0), ``signed = [lo, hi]``,
``choice = [a, b, ...]``, and for the two-vector fields ``polar = {magnitude, direction_deg}``.
The optional ``scale`` multiplies the cable effects after drawing (as
:meth:`InstrumentProfile.scaled` does). A bad file is refused naming the file, the field and the
problem; a draw that leaves a field's allowed range is refused the same way, naming the draw.

A family can also start from existing instruments: ``base`` names a profile (shipped name or
path) or ``{ choice = [...] }`` of them, each draw copies one, ``[fields]`` may then override any
field (or be empty), and ``randomise`` lists the error *directions* to draw afresh while every
magnitude stays the base's::

    [distribution]
    name = "shipped"
    base = { choice = ["A", "B", "C"] }
    scale = { uniform = [1.0, 2.0] }
    randomise = ["static_offset_mm", "roll_offset_phase_deg", "lag_axis_deg", "stretch", "skew_deg"]

``randomise`` knows these fields: ``static_offset_mm`` (turned to a uniform direction, length
kept), ``stretch`` and ``skew_deg`` (sign a coin flip), ``roll_offset_phase_deg`` (uniform in
[0, 360)) and ``lag_axis_deg`` (uniform in [-90, 90): the dead band's axis has no sign).
Files without ``base`` or ``randomise`` draw exactly what they drew before these keys existed.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .files import read_profile_text_or, tomllib
from .profile import InstrumentProfile, ProfileError, load_profile, parse_profile

DIST_DIR = Path(__file__).with_name("profiles") / "distributions"
_RULES = ("uniform", "loguniform", "signed", "choice", "polar")
_FIELDS = [
    f.name for f in dataclasses.fields(InstrumentProfile) if f.name not in ("name", "description")
]
_VEC2 = {"static_offset_mm", "stretch_ref_mm"}
#: The fields ``randomise`` may redraw, and how: a direction, a sign or an angle.
DIRECTION_FIELDS = {
    "static_offset_mm": "direction",
    "stretch": "sign",
    "skew_deg": "sign",
    "roll_offset_phase_deg": "phase",
    "lag_axis_deg": "axis",
}


class DistributionError(ProfileError):
    """A distribution file that cannot be used."""


def _pair(where: str, v: Any, ordered: bool = True) -> tuple[float, float]:
    if (
        not isinstance(v, list)
        or len(v) != 2
        or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
        or not all(math.isfinite(float(x)) for x in v)
        or (ordered and float(v[0]) > float(v[1]))
    ):
        what = "[lo, hi] with finite lo <= hi" if ordered else "two finite numbers"
        raise DistributionError(f"{where} must be {what}, got {v!r}")
    return float(v[0]), float(v[1])


@dataclass(frozen=True)
class Rule:
    """How one field is drawn: ``kind`` is "fixed" or one of the rule names."""

    kind: str
    args: Any

    def draw(self, rng: np.random.Generator) -> Any:
        k, a = self.kind, self.args
        if k == "fixed":
            return a
        if k == "uniform":
            return float(rng.uniform(*a))
        if k == "loguniform":
            return float(math.exp(rng.uniform(math.log(a[0]), math.log(a[1]))))
        if k == "signed":
            return float(rng.uniform(*a)) * (1.0 if rng.uniform() < 0.5 else -1.0)
        if k == "choice":
            return a[int(rng.integers(len(a)))]
        mag = float(rng.uniform(*a[0]))
        ang = math.radians(float(rng.uniform(*a[1])))
        return [mag * math.cos(ang), mag * math.sin(ang)]


def _as_toml_value(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


def _redirect(field: str, value: Any, rng: np.random.Generator) -> Any:
    """``value`` of a direction field with its direction drawn afresh, its magnitude kept."""
    how = DIRECTION_FIELDS[field]
    if how == "direction":
        x, y = (0.0, 0.0) if value is None else (float(value[0]), float(value[1]))
        mag, ang = math.hypot(x, y), math.radians(float(rng.uniform(0.0, 360.0)))
        return [mag * math.cos(ang), mag * math.sin(ang)]
    if how == "sign":
        mag = abs(float(value or 0.0))
        return mag if rng.uniform() < 0.5 else -mag
    if how == "phase":
        return float(rng.uniform(0.0, 360.0))
    return float(rng.uniform(-90.0, 90.0))


def _base_rule(path: str, v: Any) -> Rule:
    """``base``: a profile name or path, or ``{ choice = [...] }`` of them, loaded now."""
    where = f"{path}: [distribution].base"
    if isinstance(v, dict) and set(v) == {"choice"} and isinstance(v["choice"], list):
        names = v["choice"]
    elif isinstance(v, str):
        names = [v]
    else:
        raise DistributionError(f"{where} must be a profile name/path or {{ choice = [...] }}")
    if not names or not all(isinstance(n, str) and n for n in names):
        raise DistributionError(f"{where} must list profile names or paths, got {names!r}")
    here = Path(path).parent
    profiles = []
    for n in names:
        rel = here / n
        try:
            profiles.append(load_profile(rel if n.endswith(".toml") and rel.is_file() else n))
        except ProfileError as e:
            raise DistributionError(f"{where}: {e}") from e
    return Rule("choice", profiles) if len(profiles) > 1 else Rule("fixed", profiles[0])


def _randomise(path: str, v: Any) -> tuple[str, ...]:
    where = f"{path}: [distribution].randomise"
    if not isinstance(v, list) or not all(isinstance(f, str) for f in v):
        raise DistributionError(f"{where} must be a list of field names, got {v!r}")
    bad = [f for f in v if f not in DIRECTION_FIELDS]
    if bad:
        raise DistributionError(
            f"{where}: {bad} are not direction fields; expected some of {sorted(DIRECTION_FIELDS)}"
        )
    if len(set(v)) != len(v):
        raise DistributionError(f"{where} lists a field twice: {v!r}")
    return tuple(v)


def _rule(where: str, field: str, v: Any) -> Rule:
    if isinstance(v, bool):
        raise DistributionError(f"{where} must be a number or a rule table, got {v!r}")
    if isinstance(v, int | float):
        if field in _VEC2:
            raise DistributionError(f"{where} is a two-vector: give [x, y] or a polar rule")
        return Rule("fixed", float(v))
    if isinstance(v, list):
        if field not in _VEC2:
            raise DistributionError(f"{where} is a number: a list is allowed only for two-vectors")
        return Rule("fixed", list(_pair(where, v, ordered=False)))
    if not isinstance(v, dict) or len(v) != 1:
        raise DistributionError(f"{where} must be a number or a table with one of {_RULES}")
    kind, arg = next(iter(v.items()))
    if kind not in _RULES:
        raise DistributionError(f"{where}: unknown rule {kind!r}; expected one of {_RULES}")
    if (kind == "polar") != (field in _VEC2):
        raise DistributionError(f"{where}: 'polar' is the only rule for two-vector fields")
    if kind == "choice":
        if not isinstance(arg, list) or not arg:
            raise DistributionError(f"{where}.choice must be a non-empty list")
        return Rule(kind, list(arg))
    if kind == "polar":
        if not isinstance(arg, dict) or set(arg) != {"magnitude", "direction_deg"}:
            raise DistributionError(f"{where}.polar needs exactly magnitude and direction_deg")
        mag = _pair(f"{where}.polar.magnitude", arg["magnitude"])
        if mag[0] < 0:
            raise DistributionError(f"{where}.polar.magnitude must be >= 0")
        return Rule(kind, (mag, _pair(f"{where}.polar.direction_deg", arg["direction_deg"])))
    lo, hi = _pair(f"{where}.{kind}", arg)
    if kind == "loguniform" and lo <= 0:
        raise DistributionError(f"{where}.loguniform needs lo > 0")
    if kind == "signed" and lo < 0:
        raise DistributionError(f"{where}.signed takes magnitudes: lo must be >= 0")
    return Rule(kind, (lo, hi))


@dataclass(frozen=True)
class InstrumentDistribution:
    """A family of instruments; :meth:`draw` gives one member."""

    name: str
    description: str
    rules: dict[str, Rule]
    scale: Rule
    path: str = "<string>"
    base: Rule | None = None  # "fixed" or "choice" over InstrumentProfile values
    randomise: tuple[str, ...] = ()

    def draw(self, seed: int, index: int) -> InstrumentProfile:
        """Instrument ``index`` of the draws made with ``seed`` (independent of other indices)."""
        rng = np.random.default_rng([int(seed), int(index), 0x1D57])
        values: dict[str, Any] = {}
        label = f"draw {index} of {self.name}"
        if self.base is not None:
            base: InstrumentProfile = self.base.draw(rng)
            values = {f: _as_toml_value(getattr(base, f)) for f in _FIELDS}
            label += f": {base.name}"
        values.update({f: self.rules[f].draw(rng) for f in _FIELDS if f in self.rules})
        factor = float(self.scale.draw(rng))
        for f in self.randomise:  # after the magnitudes, so a file's other draws do not shift
            values[f] = _redirect(f, values.get(f), rng)
        name = f"{self.name}-{seed}-{index:03d}"
        lines = ["[instrument]", f'name = "{name}"', f'description = "{label}"']
        for k, v in values.items():
            lines.append(f"{k} = {v!r}")
        where = f"{self.path} (seed {seed}, index {index})"
        try:
            prof = parse_profile("\n".join(lines) + "\n", where)
            if factor != 1.0:  # scaled, then checked again: the factor may leave a field's range
                prof = prof.scaled(factor, name=name)
                if self.base is not None:  # "draw 3 of shipped: B x1.40, directions redrawn"
                    redrawn = ", directions redrawn" if self.randomise else ""
                    prof = dataclasses.replace(prof, description=f"{label} x{factor:.2f}{redrawn}")
                prof = parse_profile(prof.to_toml(), f"{where} x{factor:g}")
            return prof
        except ProfileError as e:
            raise DistributionError(str(e)) from e

    def draws(self, seed: int, n: int) -> list[InstrumentProfile]:
        return [self.draw(seed, i) for i in range(n)]


def parse_distribution(text: str, path: str = "<string>") -> InstrumentDistribution:
    """Parse and check distribution TOML text (one trial draw proves every field is in range)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise DistributionError(f"{path}: not valid TOML: {e}") from e
    extra = set(doc) - {"distribution", "fields"}
    if extra:
        raise DistributionError(f"{path}: unknown table(s) {sorted(extra)}")
    head = doc.get("distribution")
    fields = doc.get("fields", {} if isinstance(head, dict) and "base" in head else None)
    if not isinstance(head, dict) or not isinstance(fields, dict):
        raise DistributionError(
            f"{path}: needs a [distribution] and a [fields] table ([fields] may be left out "
            "when [distribution].base names the instruments to start from)"
        )
    unknown = set(head) - {"name", "description", "scale", "base", "randomise"}
    if unknown:
        raise DistributionError(f"{path}: unknown key(s) {sorted(unknown)} in [distribution]")
    name = head.get("name")
    if (
        not isinstance(name, str)
        or not name
        or not name.replace("-", "").replace("_", "").isalnum()
    ):
        raise DistributionError(f"{path}: [distribution].name must be a short word, got {name!r}")
    bad = set(fields) - set(_FIELDS)
    if bad:
        raise DistributionError(f"{path}: unknown field(s) {sorted(bad)} in [fields]")
    rules = {k: _rule(f"{path}: [fields].{k}", k, v) for k, v in fields.items()}
    scale = _rule(f"{path}: [distribution].scale", "scale", head.get("scale", 1.0))
    if scale.kind not in ("fixed", "uniform", "loguniform", "choice"):
        raise DistributionError(f"{path}: [distribution].scale must be a number or a range")
    base = _base_rule(path, head["base"]) if "base" in head else None
    randomise = _randomise(path, head.get("randomise", []))
    dist = InstrumentDistribution(
        name, str(head.get("description", "")), rules, scale, path, base, randomise
    )
    # The extremes of every range must give valid profiles: check both ends once.
    _check_extremes(dist)
    return dist


def _check_extremes(dist: InstrumentDistribution) -> None:
    """Draw with every rule pinned at its low and at its high end (and from every base), so a
    range that leaves a field's allowed interval is refused when the file is loaded, not at
    draw 37."""
    bases = [dist.base] if dist.base is None or dist.base.kind == "fixed" else [
        Rule("fixed", b) for b in dist.base.args
    ]  # fmt: skip
    for end, base in ((e, b) for e in (0, 1) for b in bases):
        pinned: dict[str, Rule] = {}
        for k, r in dist.rules.items():
            if r.kind in ("uniform", "loguniform"):
                pinned[k] = Rule("fixed", r.args[end])
            elif r.kind == "signed":
                pinned[k] = Rule("fixed", r.args[1] * (1 if end else -1))
            elif r.kind == "polar":
                pinned[k] = Rule("polar", ((r.args[0][1],) * 2, r.args[1]))
            else:
                pinned[k] = r
        scale = dist.scale
        if scale.kind in ("uniform", "loguniform"):
            scale = Rule("fixed", scale.args[1])
        elif scale.kind == "choice":
            scale = Rule("fixed", max(scale.args))
        dataclasses.replace(dist, rules=pinned, scale=scale, base=base).draw(0, end)


def load_distribution(name_or_path: str | Path) -> InstrumentDistribution:
    """A shipped distribution by name (see ``sim2d/profiles/distributions``) or a TOML path."""
    s = str(name_or_path)
    shipped = DIST_DIR / f"{s}.toml"
    path = shipped if ("/" not in s and not s.endswith(".toml") and shipped.exists()) else Path(s)
    if not path.exists():
        names = ", ".join(sorted(p.stem for p in DIST_DIR.glob("*.toml")))
        raise DistributionError(
            f"no instrument distribution {s!r}: not a shipped name ({names}) and no such file"
        )
    text = read_profile_text_or(path, DistributionError, "instrument distribution")
    return parse_distribution(text, str(path))


def write_draws(dist: InstrumentDistribution, seed: int, n: int, out: Path) -> list[Path]:
    """Write draws 0..n-1 as profile TOML files into ``out``; return their paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for prof in dist.draws(seed, n):
        p = out / f"{prof.name}.toml"
        header = f"# Drawn from {dist.path}: {dist.description}\n"
        p.write_text(header + prof.to_toml())
        paths.append(p)
    return paths
