"""``ivs-deploy sweep --engine ray`` on a private Ray instance started by the sweep: the same
per-trial outcomes as the local engine, and a Ray worker killed mid-sweep costs nothing but a
retry (every trial is still stored exactly once)."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import pytest
from sweep_helpers import SMALL_TRIALS, outcomes, stored_seeds, sweep

pytest.importorskip("ray")


def test_ray_engine_gives_the_local_engines_outcomes(sweep_local_run: Path, tmp_path: Path) -> None:
    r = sweep(tmp_path, engine="ray", workers=2, chunk=1)
    assert r.trials_run == SMALL_TRIALS and r.engine == "ray"
    assert outcomes(tmp_path) == outcomes(sweep_local_run)


def _descendants(root: int) -> dict[int, str]:
    """pid -> command line of every process below ``root`` (from /proc)."""
    parent, cmd = {}, {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            parent[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
            cmd[int(d.name)] = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError, IndexError):
            continue
    out = {}
    for pid in parent:
        p = pid
        while p in parent and p != root and p > 1:
            p = parent[p]
        if p == root and pid != root:
            out[pid] = cmd[pid]
    return out


def _kill_first_chunk_worker(stop: threading.Event, killed: list[int]) -> None:
    """SIGKILL the first Ray worker seen running a sweep chunk, once it has worked a little."""
    while not stop.is_set():
        busy = [p for p, c in _descendants(os.getpid()).items() if c.startswith("ray::sweep_chunk")]
        if busy:
            time.sleep(0.5)
            if not _descendants(os.getpid()).get(busy[0], "").startswith("ray::sweep_chunk"):
                continue  # that chunk finished meanwhile: wait for one in progress
            try:
                os.kill(busy[0], signal.SIGKILL)
                killed.append(busy[0])
            except ProcessLookupError:
                continue
            return
        time.sleep(0.05)


def test_killed_ray_worker_is_retried_and_every_trial_stored_once(
    sweep_local_run: Path, tmp_path: Path
) -> None:
    stop, killed = threading.Event(), []
    killer = threading.Thread(target=_kill_first_chunk_worker, args=(stop, killed), daemon=True)
    killer.start()
    try:
        r = sweep(tmp_path, engine="ray", workers=2, chunk=2)
    finally:
        stop.set()
        killer.join(5)
    assert killed, "no Ray worker was seen running a chunk"
    pairs = stored_seeds(tmp_path)
    assert r.trials_run == SMALL_TRIALS and len(pairs) == len(set(pairs)) == SMALL_TRIALS
    assert outcomes(tmp_path) == outcomes(sweep_local_run)
