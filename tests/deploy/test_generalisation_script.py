"""scripts/generalisation.py: the hard-set screen keeps the draws with the largest UNCAL error."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _script():
    spec = importlib.util.spec_from_file_location(
        "generalisation", ROOT / "scripts/generalisation.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_hardest_keeps_largest_mean_tip_error_in_draw_order(monkeypatch) -> None:
    mod = _script()
    errors = {"d0": 2.0, "d1": 7.5, "d2": 3.0, "d3": 7.5, "d4": 9.0}
    seen = []

    def fake_evaluate(cfg, progress=False):
        seen.append((cfg.policy, cfg.instrument, cfg.trials, cfg.seed))
        mean = errors[Path(cfg.instrument).stem]
        return {"tip_error": {"all": {"mean_mm": mean}}}, []

    monkeypatch.setattr(mod, "evaluate", fake_evaluate)
    paths = [Path(f"/x/{k}.toml") for k in errors]
    kept = mod.hardest(paths, 3, trials=2, seed=123, progress=False)
    # d4 (9.0) and both 7.5s, returned in draw order
    assert [p.stem for p in kept] == ["d1", "d3", "d4"]
    assert seen == [("uncal", str(p), 2, 123) for p in paths]
    # one place for the two 7.5s: the tie goes to the earlier draw
    assert [p.stem for p in mod.hardest(paths, 2, trials=2, seed=123, progress=False)] == [
        "d1",
        "d4",
    ]
    assert [p.stem for p in mod.hardest(paths, 1, trials=1, seed=0, progress=False)] == ["d4"]


def test_hardest_of_must_cover_n() -> None:
    cmd = [sys.executable, str(ROOT / "scripts/generalisation.py"), "--model", "m.onnx",
           "--n", "5", "--hardest-of", "3"]  # fmt: skip
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "--hardest-of 3" in r.stderr
