"""Instrument profiles: shipped ones load; bad files are refused naming file and field."""

import pytest

from sim2d.profile import ProfileError, load_profile, parse_profile, shipped_profiles


def test_shipped_profiles_load():
    assert {"A", "B", "C", "ideal"} <= set(shipped_profiles())
    for name in shipped_profiles():
        p = load_profile(name)
        assert p.name == name
    ideal = load_profile("ideal")
    assert ideal.dead_band_mm == ideal.friction_lag_mm == ideal.noise_mm == 0.0
    assert ideal.static_offset_mm == (0.0, 0.0) and ideal.stretch == 0.0


def test_any_path_is_accepted(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text(load_profile("B").scaled(1.5, name="B15").to_toml())
    prof = load_profile(str(p))
    assert prof.name == "B15"
    assert prof.dead_band_mm == pytest.approx(load_profile("B").dead_band_mm * 1.5)


def _text(**over):
    lines = load_profile("A").to_toml().splitlines()
    out = []
    for line in lines:
        key = line.split(" = ")[0]
        if key in over:
            if over[key] is None:
                continue
            line = f"{key} = {over[key]}"
        out.append(line)
    return "\n".join(out)


@pytest.mark.parametrize(
    "over, words",
    [
        ({"dead_band_mm": None}, ["missing", "dead_band_mm"]),
        ({"stretch": "0.5"}, ["stretch", "out of range"]),
        ({"noise_mm": '"high"'}, ["noise_mm", "number"]),
        ({"static_offset_mm": "[1.0]"}, ["static_offset_mm", "two numbers"]),
        ({"dead_band_mm": "nan"}, ["dead_band_mm", "out of range"]),
        ({"skew_deg": "45.0"}, ["skew_deg", "out of range"]),
        ({"lag_cross_ratio": "0.0"}, ["lag_cross_ratio", "out of range"]),
    ],
)
def test_bad_fields_are_named(over, words):
    with pytest.raises(ProfileError) as e:
        parse_profile(_text(**over), "bad.toml")
    msg = str(e.value)
    assert "bad.toml" in msg
    for w in words:
        assert w in msg


def test_unknown_field_and_missing_file():
    with pytest.raises(ProfileError, match="unknown field.*wobble"):
        parse_profile(_text() + "\nwobble = 1.0\n", "x.toml")
    with pytest.raises(ProfileError, match="no instrument profile"):
        load_profile("no_such_instrument")
    with pytest.raises(ProfileError, match="not valid TOML"):
        parse_profile("[instrument\n", "y.toml")


def test_anisotropy_fields_are_optional_with_isotropic_defaults():
    """Profiles written before the joint-space fields existed still load, unchanged in meaning."""
    text = _text(lag_axis_deg=None, lag_cross_ratio=None, skew_deg=None)
    assert "skew_deg" not in text and "lag_axis_deg" not in text
    p = parse_profile(text, "old.toml")
    assert (p.lag_axis_deg, p.lag_cross_ratio, p.skew_deg) == (0.0, 1.0, 0.0)
    assert p.dead_band_mm == load_profile("A").dead_band_mm


def test_shipped_instruments_differ_in_kind():
    """A, B and C are not one family scaled: their gain errors and lag axes differ in sign/angle
    (what lets a calibration fitted to one fail on another, as on the real robot)."""
    a, b, c = (load_profile(n) for n in "ABC")
    assert len({(p.lag_axis_deg, p.lag_cross_ratio) for p in (a, b, c)}) == 3
    assert min(p.stretch for p in (a, b, c)) < 0 < max(p.stretch for p in (a, b, c))
    assert min(p.skew_deg for p in (a, b, c)) < 0 < max(p.skew_deg for p in (a, b, c))
