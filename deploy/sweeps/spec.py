"""The sweep spec: a TOML file of evaluation grids, validated on load, expanded into cells.

A spec has one ``[sweep]`` table (trials per cell and the first trial seed) and one or more
``[[grid]]`` tables. Every key of a grid other than ``name``, ``policy``, ``distribution``,
``trials`` and ``seed`` is an *axis*: a single value or a list of values, and the grid's cells
are every combination of its axes' values (docs/SWEEP.md has the full list)::

    [sweep]
    name = "baselines"
    trials = 20
    seed = 3000                 # trial i of every cell runs on seed 3000 + i

    [[grid]]
    name = "cal"
    policy = "cal"
    calibration = ["cal_A.onnx", "cal_B.onnx"]   # relative to this file's folder
    instrument = ["A", "B", "C"]                 # shipped names or profile TOML paths

    [[grid]]
    name = "drawn"
    policy = "uncal"
    distribution = { name = "lnd_1to2x", draws = 8, seed = 0 }   # 8 drawn instruments

A bad spec is refused with :class:`SpecError`, naming the file, the grid and the field.
Relative paths are taken from the spec file's folder. Files are checked when a sweep expands
its cells (:func:`deploy.sweeps.sweep.plan`), so a spec can be parsed where its models do not exist.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from deploy.core.compat import tomllib
from deploy.policy.servo import ON_UNCERTAIN
from deploy.trials.eval import EvalConfig

POLICIES = ("uncal", "cal", "ivs")
PERCEPTION = ("truth", "vision")
#: The axes of a grid, in the order cells are expanded and labelled.
AXES = (
    "instrument",
    "model",
    "ensemble_size",
    "omega",
    "kappa",
    "calibration",
    "perception",
    "camera",
    "registration",
    "on_uncertain",
    "uncertain_ticks",
)
FILE_AXES = ("model", "calibration", "registration")  # always file paths
IVS_ONLY = ("model", "ensemble_size", "omega", "kappa", "on_uncertain", "uncertain_ticks")
VISION_ONLY = ("camera", "registration")
# Cell fields that EvalConfig has under the same name.
_EVAL_FIELDS = (
    "policy",
    "instrument",
    "trials",
    "seed",
    *(a for a in AXES if a not in ("omega", "kappa")),
)
_GRID_KEYS = {"name", "policy", "distribution", "trials", "seed", *AXES}


class SpecError(ValueError):
    """A sweep spec that cannot be used."""


@dataclass(frozen=True)
class Distribution:
    """``draws`` instruments drawn from an instrument distribution (``sim2d.distribution``)."""

    source: str  # shipped distribution name or TOML path
    draws: int  # how many instruments (draw indices 0 .. draws - 1)
    seed: int = 0  # the draws' seed (draws are a pure function of file, seed and index)


@dataclass(frozen=True)
class Grid:
    """One block of a sweep: every combination of the axes' values is one cell."""

    name: str  # label of the grid's cells
    policy: str  # "uncal" | "cal" | "ivs"
    instrument: tuple[str, ...] = ()  # shipped profile names or TOML paths
    distribution: Distribution | None = None  # adds its draws to the instrument axis
    model: tuple[str | None, ...] = (None,)  # ONNX ensembles (ivs)
    ensemble_size: tuple[int | None, ...] = (None,)  # first K members (ivs; None = all)
    omega: tuple[float | None, ...] = (None,)  # termination threshold (ivs; None = the model's)
    kappa: tuple[int | None, ...] = (None,)  # members that must agree (ivs; None = the model's)
    calibration: tuple[str | None, ...] = (None,)  # ONNX calibration models (cal)
    perception: tuple[str, ...] = ("truth",)  # the coarse planner's view: "truth" | "vision"
    camera: tuple[str | None, ...] = (None,)  # camera profiles (vision; None = nominal mount)
    registration: tuple[str | None, ...] = (None,)  # registration TOMLs (vision prior)
    on_uncertain: tuple[str, ...] = ("report",)  # the model's safety signal (ivs)
    uncertain_ticks: tuple[int, ...] = (3,)  # ticks before "hold" acts (ivs)
    trials: int | None = None  # overrides the sweep's trials per cell
    seed: int | None = None  # overrides the sweep's first trial seed


@dataclass(frozen=True)
class SweepSpec:
    """What to evaluate: the grids, trials per cell and the first trial seed."""

    trials: int  # trials per cell
    seed: int  # trial i of a cell runs on seed + i
    grids: tuple[Grid, ...]
    name: str = "sweep"
    description: str = ""
    base: Path = field(default=Path("."))  # folder relative paths are taken from
    path: str = "<spec>"  # where the spec came from (error messages)

    def __post_init__(self) -> None:
        _int(self.path, "[sweep].trials", self.trials, 1)
        _int(self.path, "[sweep].seed", self.seed, 0)
        if not self.grids:
            raise SpecError(f"{self.path}: needs at least one [[grid]] table")
        names = [g.name for g in self.grids]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise SpecError(f"{self.path}: [[grid]].name {dup[0]!r} is used twice")
        for g in self.grids:
            _check_grid(self.path, g)


@dataclass(frozen=True)
class Cell:
    """One evaluation cell: a policy on an instrument with fixed settings, ``trials`` trials on
    seeds ``seed .. seed + trials - 1``. File fields hold absolute paths."""

    grid: str
    label: str  # the grid's name and the axis values that vary within the grid
    policy: str
    instrument: str  # shipped profile name or absolute TOML path
    trials: int
    seed: int
    model: str | None = None
    ensemble_size: int | None = None
    omega: float | None = None
    kappa: int | None = None
    calibration: str | None = None
    perception: str = "truth"
    camera: str | None = None
    registration: str | None = None
    on_uncertain: str = "report"
    uncertain_ticks: int = 3

    @property
    def seeds(self) -> range:
        return range(self.seed, self.seed + self.trials)

    def eval_config(self, workers: int = 1) -> EvalConfig:
        """The ``ivs-deploy eval`` configuration of this cell."""
        extra = {k: v for k, v in (("omega", self.omega), ("kappa", self.kappa)) if v is not None}
        same = {f: getattr(self, f) for f in _EVAL_FIELDS}
        return EvalConfig(**same, workers=workers, extra=extra)

    def axes(self) -> dict[str, Any]:
        """The cell's settings as table columns (files by their stem)."""
        out: dict[str, Any] = {"cell": self.label, "grid": self.grid, "policy": self.policy}
        for a in AXES:
            v = getattr(self, a)
            out[a] = Path(v).stem if isinstance(v, str) and a in (*FILE_AXES, "instrument") else v
        return out


def _where(path: str, grid: str | int, key: str) -> str:
    g = f"[[grid]] {grid!r}" if isinstance(grid, str) else f"[[grid]] #{grid + 1}"
    return f"{path}: {g}: {key}"


def _int(where: str, key: str, v: Any, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise SpecError(f"{where}: {key} must be an integer >= {lo}, got {v!r}")
    return v


def _check_grid(path: str, g: Grid) -> None:
    def bad(key: str, msg: str) -> SpecError:
        return SpecError(f"{_where(path, g.name, key)} {msg}")

    if g.policy not in POLICIES:
        raise bad("policy", f"must be one of {POLICIES}, got {g.policy!r}")
    if not g.instrument and g.distribution is None:
        raise bad("instrument", "is missing (give instrument names or paths, or a distribution)")
    for key, values in ((a, getattr(g, a)) for a in AXES):
        if not values and (key != "instrument" or g.distribution is None):
            raise bad(key, "is an empty list")
    for v in g.instrument:
        if not isinstance(v, str) or not v:
            raise bad("instrument", f"must be profile names or paths, got {v!r}")
    for a in (*FILE_AXES, "camera"):
        for v in getattr(g, a):
            if v is not None and (not isinstance(v, str) or not v):
                raise bad(a, f"must be file paths, got {v!r}")
    for v in g.ensemble_size:
        if v is not None:
            _int(_where(path, g.name, ""), "ensemble_size", v, 1)
    for v in g.kappa:
        if v is not None:
            _int(_where(path, g.name, ""), "kappa", v, 1)
    for v in g.uncertain_ticks:
        _int(_where(path, g.name, ""), "uncertain_ticks", v, 1)
    for v in g.omega:
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        if v is not None and not (ok and 0.0 < v <= 1.0):
            raise bad("omega", f"must be a number in (0, 1], got {v!r}")
    for v in g.perception:
        if v not in PERCEPTION:
            raise bad("perception", f"must be one of {PERCEPTION}, got {v!r}")
    for v in g.on_uncertain:
        if v not in ON_UNCERTAIN:
            raise bad("on_uncertain", f"must be one of {ON_UNCERTAIN}, got {v!r}")
    _check_policy_axes(g, bad)
    if g.trials is not None:
        _int(_where(path, g.name, ""), "trials", g.trials, 1)
    if g.seed is not None:
        _int(_where(path, g.name, ""), "seed", g.seed, 0)
    d = g.distribution
    if d is not None:
        if not isinstance(d.source, str) or not d.source:
            raise bad("distribution.name", f"must be a distribution name or path, got {d.source!r}")
        _int(_where(path, g.name, ""), "distribution.draws", d.draws, 1)
        _int(_where(path, g.name, ""), "distribution.seed", d.seed, 0)


def _check_policy_axes(g: Grid, bad) -> None:
    """Axes that only one policy (or only vision perception) reads must not be set elsewhere."""
    defaults = {f: Grid.__dataclass_fields__[f].default for f in AXES}
    set_axes = {a for a in AXES if getattr(g, a) != defaults[a]}
    if g.policy == "ivs" and None in g.model:
        raise bad("model", "is needed for policy 'ivs' (ONNX ensemble paths)")
    if g.policy == "cal" and None in g.calibration:
        raise bad("calibration", "is needed for policy 'cal' (ONNX calibration model paths)")
    for a in sorted(set_axes & set(IVS_ONLY)):
        if g.policy != "ivs":
            raise bad(a, f"applies to policy 'ivs' only (this grid's policy is {g.policy!r})")
    if "calibration" in set_axes and g.policy != "cal":
        raise bad("calibration", f"applies to policy 'cal' only (this grid is {g.policy!r})")
    for a in sorted(set_axes & set(VISION_ONLY)):
        if g.perception != ("vision",):
            raise bad(a, "needs perception = 'vision' (every value of the perception axis)")
    for k in g.kappa:
        for n in g.ensemble_size:
            if k is not None and n is not None and k > n:
                raise bad("kappa", f"{k} is more than ensemble_size {n}")


# --- TOML --------------------------------------------------------------------------------------
def parse_spec(text: str, path: str = "<spec>", base: Path | None = None) -> SweepSpec:
    """Parse and check sweep TOML text; relative paths are later taken from ``base``."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{path}: not valid TOML: {e}") from e
    extra = sorted(set(doc) - {"sweep", "grid"})
    if extra:
        raise SpecError(f"{path}: unknown table {extra[0]!r} (expected [sweep] and [[grid]])")
    head = doc.get("sweep")
    if not isinstance(head, dict):
        raise SpecError(f"{path}: needs a [sweep] table with trials and seed")
    unknown = sorted(set(head) - {"name", "description", "trials", "seed"})
    if unknown:
        raise SpecError(
            f"{path}: [sweep].{unknown[0]} is not a field (name, description, trials, seed)"
        )
    for key in ("trials", "seed"):
        if key not in head:
            raise SpecError(f"{path}: [sweep].{key} is missing")
    grids = doc.get("grid")
    if not isinstance(grids, list) or not grids:
        raise SpecError(f"{path}: needs at least one [[grid]] table")
    name = head.get("name", Path(path).stem)
    if not isinstance(name, str) or not name:
        raise SpecError(f"{path}: [sweep].name must be a non-empty string, got {name!r}")
    return SweepSpec(
        trials=head["trials"],
        seed=head["seed"],
        grids=tuple(_parse_grid(path, i, g) for i, g in enumerate(grids)),
        name=name,
        description=str(head.get("description", "")),
        base=base if base is not None else Path("."),
        path=path,
    )


def _parse_grid(path: str, i: int, g: Any) -> Grid:
    if not isinstance(g, dict):
        raise SpecError(f"{_where(path, i, '')} must be a table")
    name = g.get("name", f"grid{i + 1}")
    if not isinstance(name, str) or not name:
        raise SpecError(f"{_where(path, i, 'name')} must be a non-empty string, got {name!r}")
    unknown = sorted(set(g) - _GRID_KEYS)
    if unknown:
        allowed = ", ".join(sorted(_GRID_KEYS))
        raise SpecError(f"{_where(path, name, unknown[0])} is not a field (allowed: {allowed})")
    if "policy" not in g:
        raise SpecError(f"{_where(path, name, 'policy')} is missing (one of {POLICIES})")
    kw: dict[str, Any] = {"name": name, "policy": g["policy"]}
    for a in AXES:
        if a in g:
            v = g[a]
            kw[a] = tuple(v) if isinstance(v, list) else (v,)
    for key in ("trials", "seed"):
        if key in g:
            kw[key] = g[key]
    if "distribution" in g:
        kw["distribution"] = _parse_distribution(
            _where(path, name, "distribution"), g["distribution"]
        )
    return Grid(**kw)


def _parse_distribution(where: str, d: Any) -> Distribution:
    if not isinstance(d, dict):
        raise SpecError(f"{where} must be a table {{ name = ..., draws = N, seed = S }}")
    unknown = sorted(set(d) - {"name", "draws", "seed"})
    if unknown:
        raise SpecError(f"{where}.{unknown[0]} is not a field (name, draws, seed)")
    for key in ("name", "draws"):
        if key not in d:
            raise SpecError(f"{where}.{key} is missing")
    return Distribution(source=d["name"], draws=d["draws"], seed=d.get("seed", 0))


def load_spec(path: str | Path) -> SweepSpec:
    """A sweep spec from a TOML file; relative paths in it are taken from its folder."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise SpecError(f"{p}: cannot read the sweep spec: {e.strerror}") from None
    return parse_spec(text, str(p), base=p.resolve().parent)


# --- expansion ---------------------------------------------------------------------------------
def _is_shipped_profile(value: str) -> bool:
    from sim2d.profile import PROFILE_DIR  # the sim backend is the only one a sweep runs on

    return (
        "/" not in value
        and not value.endswith(".toml")
        and (PROFILE_DIR / f"{value}.toml").exists()
    )


def _is_shipped_camera(value: str) -> bool:
    from sim2d.camera_profile import CAMERA_DIR

    return Path(value).suffix != ".toml" and (CAMERA_DIR / f"{value}.toml").exists()


def _resolve(base: Path, value: str | None) -> str | None:
    if value is None:
        return None
    p = Path(value).expanduser()
    return str(p if p.is_absolute() else (base / p).resolve())


def instruments(spec: SweepSpec, g: Grid, draws_dir: Path) -> list[str]:
    """The grid's instrument axis: shipped names as they are, paths made absolute, and the
    distribution's draws written as profile TOMLs into ``draws_dir``."""
    out = [v if _is_shipped_profile(v) else str(_resolve(spec.base, v)) for v in g.instrument]
    d = g.distribution
    if d is not None:
        from sim2d.distribution import load_distribution, write_draws

        src = d.source
        if "/" in src or src.endswith(".toml"):
            src = str(_resolve(spec.base, src))
        try:
            dist = load_distribution(src)
        except ValueError as e:
            raise SpecError(f"{_where(spec.path, g.name, 'distribution.name')}: {e}") from None
        out += [str(p) for p in write_draws(dist, d.seed, d.draws, draws_dir)]
    return out


def expand(spec: SweepSpec, draws_dir: Path) -> list[Cell]:
    """Every cell of every grid, in order; drawn instruments are written into ``draws_dir``."""
    cells: list[Cell] = []
    for g in spec.grids:
        axes: dict[str, list] = {a: list(getattr(g, a)) for a in AXES}
        axes["instrument"] = instruments(spec, g, draws_dir)
        for a in (*FILE_AXES, "camera"):
            axes[a] = [
                v
                if v is None or (a == "camera" and _is_shipped_camera(v))
                else _resolve(spec.base, v)
                for v in axes[a]
            ]
        varying = [a for a in AXES if len(axes[a]) > 1]
        for combo in itertools.product(*(axes[a] for a in AXES)):
            values = dict(zip(AXES, combo, strict=True))
            parts = [g.name]
            for a in varying:
                v = values[a]
                shown = Path(v).stem if isinstance(v, str) and ("/" in v) else v
                parts.append(f"{a}={shown}")
            cells.append(
                Cell(
                    grid=g.name,
                    label=" ".join(parts),
                    policy=g.policy,
                    trials=g.trials if g.trials is not None else spec.trials,
                    seed=g.seed if g.seed is not None else spec.seed,
                    **values,
                )
            )
    labels = [c.label for c in cells]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise SpecError(
            f"{spec.path}: two cells are both {dup[0]!r} (an axis lists a value twice?)"
        )
    return cells


def file_fields(cfg: EvalConfig) -> dict[str, str]:
    """The fields of ``cfg`` that name files on this machine (shipped names excluded): what a
    remote worker needs copied, and what a cell's key hashes."""
    out = {}
    for a in FILE_AXES:
        v = getattr(cfg, a)
        if v is not None:
            out[a] = v
    if not _is_shipped_profile(cfg.instrument):
        out["instrument"] = cfg.instrument
    if cfg.camera is not None and not _is_shipped_camera(cfg.camera):
        out["camera"] = cfg.camera
    return out
