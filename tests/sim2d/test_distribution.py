"""Instrument distributions: parsing, refusal of bad files, reproducible and valid draws."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim2d import PegWorld
from sim2d.distribution import (
    DistributionError,
    load_distribution,
    parse_distribution,
    write_draws,
)
from sim2d.profile import load_profile

BASE = """
[distribution]
name = "t"
description = "test"
{scale}

[fields]
dead_band_mm = {{ uniform = [0.2, 1.0] }}
friction_lag_mm = 0.4
cable_stiffness = 2500.0
static_offset_mm = {{ polar = {{ magnitude = [1.0, 2.0], direction_deg = [0.0, 360.0] }} }}
roll_offset_mm = {{ loguniform = [0.5, 2.0] }}
roll_offset_phase_deg = {{ choice = [0.0, 90.0] }}
stretch = {{ signed = [0.01, 0.04] }}
stretch_ref_mm = [50.7, 31.5]
noise_mm = 0.3
noise_len_mm = 10.0
{extra}
"""


def _dist(scale: str = "", extra: str = ""):
    return parse_distribution(BASE.format(scale=scale, extra=extra), "t.toml")


def test_draws_are_reproducible_valid_and_cover_the_ranges() -> None:
    d = _dist()
    a, b = d.draws(7, 40), d.draws(7, 40)
    assert [p.to_toml() for p in a] == [p.to_toml() for p in b]
    assert d.draw(7, 3).to_toml() == a[3].to_toml()  # an index does not depend on the others
    assert d.draw(8, 3).to_toml() != a[3].to_toml()
    bands = np.array([p.dead_band_mm for p in a])
    assert bands.min() >= 0.2 and bands.max() <= 1.0 and bands.std() > 0.1
    mags = [math.hypot(*p.static_offset_mm) for p in a]
    assert min(mags) >= 1.0 - 1e-9 and max(mags) <= 2.0 + 1e-9
    signs = {math.copysign(1, p.stretch) for p in a}
    assert signs == {-1.0, 1.0}
    assert all(0.01 <= abs(p.stretch) <= 0.04 for p in a)
    assert {p.roll_offset_phase_deg for p in a} == {0.0, 90.0}
    assert all(p.name.startswith("t-7-") for p in a)


def test_scale_multiplies_the_cable_effects() -> None:
    fixed = _dist()
    doubled = _dist(scale="scale = 2.0")
    p, q = fixed.draw(1, 0), doubled.draw(1, 0)
    assert q.dead_band_mm == pytest.approx(2 * p.dead_band_mm)
    assert q.stretch == pytest.approx(2 * p.stretch)
    assert q.cable_stiffness == p.cable_stiffness


@pytest.mark.parametrize(
    ("extra", "scale", "needle"),
    [
        ("skew_deg = { uniform = [1.0, 0.5] }", "", "lo <= hi"),
        ("skew_deg = { gaussian = [0.0, 1.0] }", "", "unknown rule"),
        ("skew_deg = { uniform = [0.0, 30.0] }", "", "skew_deg"),  # leaves the profile's range
        ("bogus = 1.0", "", "unknown field"),
        ("skew_deg = [1.0, 2.0]", "", "two-vectors"),
        ("", "scale = { uniform = [1.0, 20.0] }", "out of range"),  # 20x dead band > 5 mm
    ],
)
def test_bad_files_are_refused_naming_the_problem(extra: str, scale: str, needle: str) -> None:
    with pytest.raises(DistributionError, match=needle):
        _dist(scale=scale, extra=extra)


def test_a_missing_field_is_named() -> None:
    text = BASE.format(scale="", extra="").replace("noise_mm = 0.3\n", "")
    with pytest.raises(DistributionError, match="noise_mm"):
        parse_distribution(text, "t.toml")


def test_shipped_distribution_draws_instruments_the_world_runs(tmp_path) -> None:
    d = load_distribution("lnd_1to2x")
    paths = write_draws(d, seed=5, n=3, out=tmp_path)
    assert len(paths) == 3
    for p in paths:
        prof = load_profile(p)  # a written draw is an ordinary profile file
        assert prof.to_toml() == d.draw(5, int(p.stem.rsplit("-", 1)[1])).to_toml()
    w = PegWorld(str(paths[0]), seed=0, render=False)
    w.clock.sleep(0.5)
    assert np.all(np.isfinite(w.judge.tip_error()))


def test_unknown_distribution_name_is_refused() -> None:
    with pytest.raises(DistributionError, match="no instrument distribution"):
        load_distribution("nope")


def test_sample_profiles_cli_writes_loadable_draws(tmp_path, capsys) -> None:
    from sim2d.cli import main

    assert (
        main(["sample-profiles", "lnd_1to2x", "--n", "2", "--seed", "9", "--out", str(tmp_path)])
        == 0
    )
    written = capsys.readouterr().out.split()
    assert len(written) == 2 and all(load_profile(p).name.startswith("lnd-9-") for p in written)
    with pytest.raises(SystemExit) as e:  # a usage error, as argparse's own
        main(["sample-profiles", "lnd_1to2x", "--n", "0", "--out", str(tmp_path)])
    assert e.value.code == 2


BASED = """
[distribution]
name = "s"
base = {base}
scale = {{ uniform = [1.0, 2.0] }}
randomise = {randomise}
{fields}
"""


def _based(base: str = '{ choice = ["A", "B", "C"] }', randomise: str = "[]", fields: str = ""):
    return parse_distribution(BASED.format(base=base, randomise=randomise, fields=fields), "s.toml")


def test_a_base_keeps_a_shipped_instruments_magnitudes_and_redraws_its_directions() -> None:
    every = '["static_offset_mm", "roll_offset_phase_deg", "lag_axis_deg", "stretch", "skew_deg"]'
    d = _based(randomise=every)
    shipped = {n: load_profile(n) for n in "ABC"}
    draws = d.draws(3, 60)
    seen_bases, signs, angles = set(), set(), []
    for p in draws:
        base_name = p.description.split(": ")[1].split()[0]
        b = shipped[base_name]
        seen_bases.add(base_name)
        factor = p.dead_band_mm / b.dead_band_mm
        assert 1.0 <= factor <= 2.0
        # every magnitude is the base's times one factor, only directions differ
        assert p.friction_lag_mm == pytest.approx(b.friction_lag_mm * factor)
        assert math.hypot(*p.static_offset_mm) == pytest.approx(
            math.hypot(*b.static_offset_mm) * factor
        )
        assert abs(p.stretch) == pytest.approx(abs(b.stretch) * factor)
        assert abs(p.skew_deg) == pytest.approx(abs(b.skew_deg) * factor)
        assert p.lag_cross_ratio == b.lag_cross_ratio and p.stretch_ref_mm == b.stretch_ref_mm
        assert -90.0 <= p.lag_axis_deg < 90.0 and 0.0 <= p.roll_offset_phase_deg < 360.0
        signs.add((math.copysign(1, p.stretch), math.copysign(1, p.skew_deg)))
        angles.append(math.degrees(math.atan2(p.static_offset_mm[1], p.static_offset_mm[0])))
    assert seen_bases == {"A", "B", "C"}
    assert len(signs) == 4  # both signs of stretch and skew, in every combination
    assert np.histogram(angles, bins=4, range=(-180, 180))[0].min() >= 5  # any direction


def test_a_base_without_randomise_draws_only_the_scale() -> None:
    d = _based(base='"B"', fields="[fields]\nnoise_mm = 0.1\n")
    b = load_profile("B")
    p = d.draw(0, 0)
    f = p.dead_band_mm / b.dead_band_mm
    assert p.static_offset_mm == pytest.approx(tuple(f * v for v in b.static_offset_mm))
    assert p.skew_deg == pytest.approx(f * b.skew_deg) and p.lag_axis_deg == b.lag_axis_deg
    assert p.noise_mm == pytest.approx(0.1 * f)  # a [fields] entry overrides the base


@pytest.mark.parametrize(
    ("base", "randomise", "needle"),
    [
        ('"Z"', "[]", "no instrument profile 'Z'"),
        ("3", "[]", "base must be"),
        ("{ choice = [] }", "[]", "base must list"),
        ('"A"', '["dead_band_mm"]', "not direction fields"),
        ('"A"', '["stretch", "stretch"]', "twice"),
        ('"A"', '"stretch"', "list of field names"),
    ],
)
def test_bad_base_or_randomise_is_refused(base: str, randomise: str, needle: str) -> None:
    with pytest.raises(DistributionError, match=needle):
        _based(base=base, randomise=randomise)


def test_files_without_base_draw_what_they_drew_before() -> None:
    # Draw 0 of the shipped lnd_1to2x at seed 61000, as written before base/randomise existed.
    p = load_distribution("lnd_1to2x").draw(61000, 0)
    assert p.dead_band_mm == pytest.approx(1.0100705084109418, rel=1e-12)
    assert p.static_offset_mm[0] == pytest.approx(-2.5365186809438893, rel=1e-12)


def test_the_shipped_instrument_family_loads_and_runs(tmp_path) -> None:
    d = load_distribution("shipped_1to2x")
    assert d.base is not None and len(d.randomise) == 5
    (path,) = write_draws(d, seed=4, n=1, out=tmp_path)
    w = PegWorld(str(path), seed=0, render=False)
    w.clock.sleep(0.5)
    assert np.all(np.isfinite(w.judge.tip_error()))
