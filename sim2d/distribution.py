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
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .profile import InstrumentProfile, ProfileError, parse_profile

DIST_DIR = Path(__file__).with_name("profiles") / "distributions"
_RULES = ("uniform", "loguniform", "signed", "choice", "polar")
_FIELDS = [
    f.name for f in dataclasses.fields(InstrumentProfile) if f.name not in ("name", "description")
]
_VEC2 = {"static_offset_mm", "stretch_ref_mm"}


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

    def draw(self, seed: int, index: int) -> InstrumentProfile:
        """Instrument ``index`` of the draws made with ``seed`` (independent of other indices)."""
        rng = np.random.default_rng([int(seed), int(index), 0x1D57])
        values: dict[str, Any] = {f: self.rules[f].draw(rng) for f in _FIELDS if f in self.rules}
        factor = float(self.scale.draw(rng))
        name = f"{self.name}-{seed}-{index:03d}"
        lines = ["[instrument]", f'name = "{name}"', f'description = "draw {index} of {self.name}"']
        for k, v in values.items():
            lines.append(f"{k} = {v!r}")
        where = f"{self.path} (seed {seed}, index {index})"
        try:
            prof = parse_profile("\n".join(lines) + "\n", where)
            if factor != 1.0:  # scaled, then checked again: the factor may leave a field's range
                prof = prof.scaled(factor, name=name)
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
    head, fields = doc.get("distribution"), doc.get("fields")
    if not isinstance(head, dict) or not isinstance(fields, dict):
        raise DistributionError(f"{path}: needs a [distribution] and a [fields] table")
    unknown = set(head) - {"name", "description", "scale"}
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
    dist = InstrumentDistribution(name, str(head.get("description", "")), rules, scale, path)
    # The extremes of every range must give valid profiles: check both ends once.
    _check_extremes(dist)
    return dist


def _check_extremes(dist: InstrumentDistribution) -> None:
    """Draw with every rule pinned at its low and at its high end, so a range that leaves a
    field's allowed interval is refused when the file is loaded, not at draw 37."""
    for end in (0, 1):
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
        dataclasses.replace(dist, rules=pinned, scale=scale).draw(0, end)


def load_distribution(name_or_path: str | Path) -> InstrumentDistribution:
    """A shipped distribution by name (see ``sim2d/profiles/distributions``) or a TOML path."""
    s = str(name_or_path)
    shipped = DIST_DIR / f"{s}.toml"
    path = shipped if ("/" not in s and not s.endswith(".toml") and shipped.exists()) else Path(s)
    if not path.is_file():
        names = ", ".join(sorted(p.stem for p in DIST_DIR.glob("*.toml")))
        raise DistributionError(
            f"no instrument distribution {s!r}: not a shipped name ({names}) and no such file"
        )
    return parse_distribution(path.read_text(), str(path))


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
