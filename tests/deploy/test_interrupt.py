"""Ctrl-C keeps what finished: eval writes the table and JSON of the trials done, its workers
die quietly, and commands that resume say so."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import deploy.trials.eval as ev
from deploy.cli import main as deploy_main
from deploy.core import conventions as cc


def _interrupt_after_progress(cmd: list[str], total: int, limit_s: float = 120.0) -> str:
    """Runs ``cmd`` in a process group of its own; once its progress bar shows a finished item,
    sends SIGINT to the whole group, as a terminal's Ctrl-C does. Asserts exit 130 within 20 s
    of it; returns stderr."""
    p = subprocess.Popen(cmd, stderr=subprocess.PIPE, start_new_session=True)
    chunks: list[bytes] = []
    reader = threading.Thread(target=lambda: chunks.extend(iter(lambda: p.stderr.read1(4096), b"")))
    reader.start()
    done = re.compile(rb"\b[1-9]\d*/%d\b" % total)
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline and not done.search(b"".join(chunks)) and p.poll() is None:
        time.sleep(0.05)
    assert done.search(b"".join(chunks)) and p.poll() is None, b"".join(chunks)[-2000:]
    os.killpg(p.pid, signal.SIGINT)
    t0 = time.monotonic()
    p.wait(timeout=60)
    reader.join(10)
    err = b"".join(chunks).decode(errors="replace")
    assert p.returncode == 130 and time.monotonic() - t0 < 20.0, (p.returncode, err[-2000:])
    return err


def test_eval_interrupted_keeps_the_finished_trials(tmp_path: Path, monkeypatch, capsys) -> None:
    real = ev.run_one_trial

    def trial(cfg, seed, *a, **k):
        if seed == cfg.seed + 2:  # Ctrl-C during the third trial
            raise KeyboardInterrupt
        return real(cfg, seed, *a, **k)

    monkeypatch.setattr(ev, "run_one_trial", trial)
    out = tmp_path / "eval.json"
    argv = ["eval", "--policy", "uncal", "--trials", "5", "--seed", "70", "--workers", "1"]
    rc = deploy_main([*argv, "--json", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 130
    s = json.loads(out.read_text())
    assert s["interrupted"] == {"trials_done": 2, "trials_asked": 5}
    assert [r["seed"] for r in s["trial_rows"]] == [70, 71] and s["trials"] == 2
    assert "interrupted after 2 of 5 trials: seeds 70..71" in err and str(out) in err


def test_eval_interrupted_before_any_trial_is_a_plain_interrupt(monkeypatch, capsys) -> None:
    def trial(cfg, seed, *a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(ev, "run_one_trial", trial)
    rc = deploy_main(
        ["eval", "--policy", "uncal", "--trials", "3", "--workers", "1", "--no-progress"]
    )
    assert rc == 130 and capsys.readouterr().err.strip().endswith("ivs-deploy: interrupted")


@pytest.mark.parametrize("resumable", [True, False])
def test_an_interrupted_command_that_resumes_says_so(resumable: bool, capsys) -> None:
    def build():
        p = cc.parser("tool", None)
        sub = cc.subparsers(p)
        s = sub.add_parser("job", help="a long job")
        s.set_defaults(resumable=resumable)
        return p

    def dispatch(a):
        raise KeyboardInterrupt

    assert cc.run("tool", build, ["job"], dispatch) == 130
    err = capsys.readouterr().err
    assert ("rerun the same command to resume" in err) is resumable


def test_sigint_to_a_parallel_eval_ends_quietly_with_what_finished(tmp_path: Path) -> None:
    """What a terminal's Ctrl-C does: SIGINT to the whole process group, workers included."""
    out = tmp_path / "eval.json"
    cmd = [sys.executable, "-m", "deploy.cli", "eval", "--policy", "uncal", "--trials", "12",
           "--seed", "80", "--workers", "2", "--json", str(out)]  # fmt: skip
    err = _interrupt_after_progress(cmd, total=12)
    assert "Traceback" not in err and "ForkPoolWorker" not in err and "SpawnPoolWorker" not in err
    s = json.loads(out.read_text())
    n = s["interrupted"]["trials_done"]
    assert 1 <= n < 12 and [r["seed"] for r in s["trial_rows"]] == list(range(80, 80 + n))


def test_sigint_to_a_sweep_ends_it_at_once_and_a_rerun_resumes(tmp_path: Path) -> None:
    from sweep_helpers import SMALL, sweep

    text = SMALL.replace("trials = 2", "trials = 6")  # 18 trials of about 1 s
    spec = tmp_path / "small.toml"
    spec.write_text(text)
    out = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "deploy.cli", "sweep", str(spec), "--out", str(out),
           "--workers", "2", "--chunk", "1"]  # fmt: skip
    err = _interrupt_after_progress(cmd, total=18)
    assert "Traceback" not in err and "rerun the same command to resume" in err, err
    stored = len(list((out / "trials").glob("*/*.json")))
    assert 1 <= stored < 18, stored
    r = sweep(out, text, workers=2)  # the rerun takes up what was stored
    assert r.trials_reused == stored and r.trials_run == 18 - stored
