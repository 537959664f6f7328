"""Sweep specs: malformed ones are refused naming the field; good ones expand as documented."""

from __future__ import annotations

from pathlib import Path

import pytest

from deploy import cli
from deploy.sweeps.spec import SpecError, expand, load_spec, parse_spec
from deploy.sweeps.sweep import plan

HEAD = "[sweep]\ntrials = 2\nseed = 3000\n"
UNCAL = '[[grid]]\nname = "g"\npolicy = "uncal"\ninstrument = "A"\n'


def _grid(body: str) -> str:
    return HEAD + '[[grid]]\nname = "g"\n' + body


@pytest.mark.parametrize(
    ("text", "names"),
    [
        ("not toml = = 1", "not valid TOML"),
        ('[sweep]\nseed = 1\n' + UNCAL, "[sweep].trials is missing"),
        ('[sweep]\ntrials = 0\nseed = 1\n' + UNCAL, "[sweep].trials must be an integer >= 1"),
        ('[sweep]\ntrials = 2\nseed = -1\n' + UNCAL, "[sweep].seed must be an integer >= 0"),
        ('[sweep]\ntrials = 2\nseed = 1\nworkers = 2\n' + UNCAL, "[sweep].workers is not a field"),
        (HEAD, "needs at least one [[grid]]"),
        (HEAD + UNCAL + "[extra]\nx = 1\n", "unknown table 'extra'"),
        (_grid('policy = "uncal"\ninstrumnet = "A"\n'), "'g': instrumnet is not a field"),
        (_grid('instrument = "A"\n'), "'g': policy is missing"),
        (_grid('policy = "best"\ninstrument = "A"\n'), "'g': policy must be one of"),
        (_grid('policy = "uncal"\n'), "'g': instrument is missing"),
        (_grid('policy = "uncal"\ninstrument = []\n'), "'g': instrument is missing"),
        (_grid('policy = "ivs"\ninstrument = "A"\n'), "'g': model is needed for policy 'ivs'"),
        (_grid('policy = "cal"\ninstrument = "A"\n'), "'g': calibration is needed"),
        (_grid('policy = "uncal"\ninstrument = "A"\nmodel = "m.onnx"\n'), "'g': model applies to policy 'ivs' only"),
        (_grid('policy = "ivs"\ninstrument = "A"\nmodel = "m.onnx"\ncalibration = "c.onnx"\n'), "'g': calibration applies to policy 'cal' only"),
        (_grid('policy = "ivs"\ninstrument = "A"\nmodel = "m.onnx"\nomega = [0.7, 1.5]\n'), "'g': omega must be a number in (0, 1]"),
        (_grid('policy = "ivs"\ninstrument = "A"\nmodel = "m.onnx"\nensemble_size = 0\n'), "ensemble_size must be an integer >= 1"),
        (_grid('policy = "ivs"\ninstrument = "A"\nmodel = "m.onnx"\nensemble_size = 2\nkappa = 3\n'), "'g': kappa 3 is more than ensemble_size 2"),
        (_grid('policy = "uncal"\ninstrument = "A"\nperception = "xray"\n'), "'g': perception must be one of"),
        (_grid('policy = "uncal"\ninstrument = "A"\ncamera = "mount_left"\n'), "'g': camera needs perception = 'vision'"),
        (_grid('policy = "ivs"\ninstrument = "A"\nmodel = "m.onnx"\non_uncertain = "panic"\n'), "'g': on_uncertain must be one of"),
        (_grid('policy = "uncal"\ndistribution = { name = "lnd_1to2x", draws = 0 }\n'), "distribution.draws must be an integer >= 1"),
        (_grid('policy = "uncal"\ndistribution = { draws = 2 }\n'), "'g': distribution.name is missing"),
        (_grid('policy = "uncal"\ndistribution = { name = "lnd_1to2x", draws = 2, sed = 1 }\n'), "'g': distribution.sed is not a field"),
        (HEAD + UNCAL + UNCAL, "[[grid]].name 'g' is used twice"),
    ],
)  # fmt: skip
def test_malformed_spec_is_refused_naming_the_field(text: str, names: str) -> None:
    with pytest.raises(SpecError) as e:
        parse_spec(text, "bad.toml")
    assert str(e.value).startswith("bad.toml: ") and names in str(e.value), str(e.value)


def test_files_and_model_limits_are_checked_before_any_trial(
    tmp_path: Path, assets_dir: Path
) -> None:
    missing = _grid('policy = "ivs"\ninstrument = "A"\nmodel = "nope.onnx"\n')
    with pytest.raises(SpecError, match=r"'g': model: .*nope\.onnx: no such file"):
        plan(parse_spec(missing, "s.toml", base=tmp_path), tmp_path)
    model = assets_dir / "regress_A_k4.onnx"
    too_big = _grid(
        f'policy = "ivs"\ninstrument = "A"\nmodel = "{model}"\nensemble_size = [2, 9]\n'
    )
    with pytest.raises(SpecError, match=r"cell 'g ensemble_size=9'.*members must be 1\.\.4"):
        plan(parse_spec(too_big, "s.toml"), tmp_path)
    bad_dist = _grid('policy = "uncal"\ndistribution = { name = "no_such_dist", draws = 1 }\n')
    with pytest.raises(SpecError, match=r"'g': distribution.name: no instrument distribution"):
        plan(parse_spec(bad_dist, "s.toml"), tmp_path)


def test_grids_expand_to_every_combination(tmp_path: Path, assets_dir: Path) -> None:
    text = HEAD + (
        '[[grid]]\nname = "k"\npolicy = "ivs"\nmodel = "assets/regress_A_k4.onnx"\n'
        'ensemble_size = [2, 4]\nomega = [0.7, 0.9]\ninstrument = "B"\ntrials = 5\n'
        '[[grid]]\nname = "drawn"\npolicy = "uncal"\ninstrument = "A"\n'
        'distribution = { name = "lnd_1to2x", draws = 2, seed = 7 }\n'
    )
    cells = expand(parse_spec(text, "s.toml", base=assets_dir.parent), tmp_path)
    assert [c.label for c in cells] == [
        "k ensemble_size=2 omega=0.7", "k ensemble_size=2 omega=0.9",
        "k ensemble_size=4 omega=0.7", "k ensemble_size=4 omega=0.9",
        "drawn instrument=A", "drawn instrument=lnd-7-000", "drawn instrument=lnd-7-001",
    ]  # fmt: skip
    assert cells[0].model == str(assets_dir / "regress_A_k4.onnx")  # relative to the spec
    assert [c.trials for c in cells] == [5] * 4 + [2] * 3 and cells[0].seeds == range(3000, 3005)
    assert cells[0].eval_config().extra == {"omega": 0.7}
    assert Path(cells[-1].instrument).is_file() and Path(cells[-1].instrument).parent == tmp_path


def test_shipped_example_spec_plans(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[2]
    spec = load_spec(root / "sweeps" / "example.toml")
    planned = plan(spec, tmp_path)
    assert len({p.key for p in planned}) == len(planned) >= 2


def test_cli_refuses_a_bad_spec_in_one_line(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(_grid('policy = "uncal"\ninstrument = "A"\nomega = 0.5\n'))
    assert cli.main(["sweep", str(bad), "--out", str(tmp_path / "out"), "-q"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "omega applies to policy 'ivs' only" in err[0], err
    assert cli.main(["sweep", str(bad), "--out", str(tmp_path / "o"), "--address", "x:1"]) == 2


def test_ray_engine_without_ray_says_what_to_install(monkeypatch, tmp_path: Path, capsys) -> None:
    import sys

    from deploy.sweeps.ray_engine import import_ray

    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(ImportError, match=r"pip install 'ivs\[ray\]'"):
        import_ray()
    spec = tmp_path / "s.toml"
    spec.write_text(HEAD + UNCAL)
    assert cli.main(["sweep", str(spec), "--out", str(tmp_path / "o"), "--engine", "ray"]) == 1
    assert "pip install 'ivs[ray]'" in capsys.readouterr().err
