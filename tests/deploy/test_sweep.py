"""``ivs-deploy sweep`` on the local engine: eval's summaries, every trial exactly once, a
SIGKILLed sweep resumes without redoing finished trials, a changed model reruns only its cells."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import onnx
from sweep_helpers import SMALL, SMALL_TRIALS, outcomes, stored_seeds, sweep

from deploy.trials.eval import EvalConfig, evaluate


def test_cells_are_evals_summaries_and_tables_are_tidy(sweep_local_run: Path) -> None:
    cells = json.loads((sweep_local_run / "cells.json").read_text())
    direct, _ = evaluate(EvalConfig(instrument="B", trials=2, seed=3000, workers=1), progress=False)
    mine = cells["uncal instrument=B"]
    for k in ("transfers_succeeded", "transfers_attempted", "intervals", "trial_rows", "tip_error"):
        assert mine[k] == direct[k], k
    rows = outcomes(sweep_local_run)
    assert len(rows) == SMALL_TRIALS and sorted(stored_seeds(sweep_local_run)) == sorted(
        (r["cell_key"], int(r["seed"])) for r in rows
    )
    import pyarrow.parquet as pq

    assert pq.read_table(sweep_local_run / "trials.parquet").num_rows == SMALL_TRIALS
    assert pq.read_table(sweep_local_run / "cells.parquet").num_rows == 3
    assert (sweep_local_run / "cells.csv").read_text().count("\n") == 4


def test_a_second_run_reuses_everything_and_more_trials_reuse_the_first(
    sweep_local_run: Path, tmp_path: Path
) -> None:
    out = tmp_path / "copy"
    shutil.copytree(sweep_local_run, out)
    again = sweep(out)
    assert again.trials_run == 0 and again.trials_reused == SMALL_TRIALS
    more = sweep(out, text=SMALL.replace("trials = 2", "trials = 3").replace(
        'instrument = ["A", "B"]', 'instrument = "A"'))  # fmt: skip
    assert [c.ran for c in more.cells] == [1, 1] and more.trials_reused == 4


def test_sigkilled_sweep_resumes_without_redoing_finished_trials(
    sweep_local_run: Path, tmp_path: Path
) -> None:
    spec = tmp_path / "small.toml"
    spec.write_text(SMALL)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "deploy.cli", "sweep", str(spec), "--out", str(out),
           "--workers", "1", "--chunk", "1", "--no-progress", "--no-plot", "-q"]  # fmt: skip
    proc = subprocess.Popen(cmd, start_new_session=True)
    deadline = time.monotonic() + 60
    while len(list(out.glob("trials/*/*.json"))) < 2 and time.monotonic() < deadline:
        assert proc.poll() is None, "the sweep ended before it could be killed"
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = {f: (f.stat().st_mtime_ns, f.read_bytes()) for f in out.glob("trials/*/*.json")}
    finished = len(stored_seeds(out))
    assert 2 <= finished < SMALL_TRIALS and not (out / "trials.csv").exists()

    r = sweep(out)
    assert r.trials_reused == finished and r.trials_run == SMALL_TRIALS - finished
    for f, (mtime, data) in before.items():  # finished chunks were not touched
        assert f.stat().st_mtime_ns == mtime and f.read_bytes() == data
    pairs = stored_seeds(out)
    assert len(pairs) == len(set(pairs)) == SMALL_TRIALS  # every trial exactly once
    assert outcomes(out) == outcomes(sweep_local_run)  # and as a sweep that was never killed


def _touch_model(src: Path, dst: Path, note: str) -> None:
    """A copy of ``src`` whose bytes differ (one more metadata entry): a 'changed model'."""
    proto = onnx.load(str(src))
    entry = proto.metadata_props.add()
    entry.key, entry.value = "note", note
    onnx.save(proto, str(dst))


def test_changed_model_reruns_only_its_cells(tmp_path: Path, assets_dir: Path) -> None:
    model = tmp_path / "m.onnx"
    _touch_model(assets_dir / "regress_A_k4.onnx", model, "first")
    text = """
[sweep]
trials = 1
seed = 3100
[[grid]]
name = "uncal"
policy = "uncal"
instrument = "A"
[[grid]]
name = "ivs"
policy = "ivs"
model = "m.onnx"
instrument = "A"
"""
    out = tmp_path / "out"
    first = sweep(out, text=text, base=tmp_path)
    assert [c.ran for c in first.cells] == [1, 1]
    _touch_model(assets_dir / "regress_A_k4.onnx", model, "second")
    second = sweep(out, text=text, base=tmp_path)
    assert [c.ran for c in second.cells] == [0, 1]
    assert second.cells[0].key == first.cells[0].key != second.cells[1].key != first.cells[1].key
    assert len(outcomes(out)) == 2  # the tables hold the current cells only
