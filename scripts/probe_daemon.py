"""Probe a daemon build with hostile inputs and print the figures as JSON.

    python scripts/probe_daemon.py                      # this checkout
    python scripts/probe_daemon.py --tree /tmp/old      # another checkout (e.g. an older commit)

What it measures, against a daemon started from ``--tree`` over a session that moves nothing and
counts motion calls:

- the malformed-request fuzz (``deploy.daemon.probe.fuzz``, ``--requests`` of them): requests
  tried, status counts, 5xx, motions, non-JSON lines on the daemon's stderr;
- ``/health`` latency p50/p99 while ``--burst`` connections arrive at once (``--rounds`` times);
- the model loader of that tree against every edit in ``deploy.daemon.probe.MODEL_EDITS`` of
  ``--model`` and against paths that are not model files: how many load silently.

The generator and the edits come from this checkout; only the daemon and the loader come from
``--tree``, so two trees are probed with identical inputs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(HERE))

from deploy.daemon.probe import MODEL_EDITS, burst_health, fuzz, http_get  # noqa: E402

# Run with PYTHONPATH=<tree>: a daemon over a session that records motion calls (stdlib only,
# so it works with any build that has deploy.daemon.serve(cfg, session)).
SERVE_CHILD = r"""
import sys, threading
from deploy.daemon import ServeConfig, serve
class CountingSession:
    def __init__(self): self.motions = 0; self.lock = threading.Lock()
    def _move(self):
        with self.lock: self.motions += 1
        return {"status": "done"}
    def run_trial(self, **kw): return self._move()
    def run_subtask(self, **kw): return self._move()
    def abort(self): pass
    def status(self): return {"backend": "counting"}
    def metrics(self): return {"motions": self.motions}
sys.exit(serve(ServeConfig(port=0), CountingSession()))
"""

# Run with PYTHONPATH=<tree>: try to load each model path; print what happened as JSON.
LOAD_CHILD = r"""
import json, sys
from deploy.policy.onnx_policy import OnnxEnsemble
out = {}
for path in sys.argv[1:]:
    try:
        OnnxEnsemble(path, warmup=0)
        out[path] = None
    except Exception as e:
        out[path] = f"{type(e).__name__}: {e}"
print(json.dumps(out))
"""


def _env(tree: Path) -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    env.pop("IVS_DEPLOY_TOKEN", None)
    return env


def start_daemon(tree: Path) -> tuple[subprocess.Popen, int, list[str]]:
    """The daemon of ``tree`` in a child process (run in ``tree``, so its ``deploy`` is the one
    imported); its stderr is drained into the returned list, so logging never blocks it."""
    proc = subprocess.Popen(
        [sys.executable, "-c", SERVE_CHILD],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        env=_env(tree),
        cwd=tree,
        text=True,
    )
    lines: list[str] = []
    port: list[int] = []
    ready = threading.Event()

    def drain() -> None:
        for line in proc.stderr:
            lines.append(line)
            if not ready.is_set():
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue
                if rec.get("msg") == "listening":
                    port.append(int(rec["port"]))
                    ready.set()
        ready.set()

    threading.Thread(target=drain, daemon=True).start()
    if not ready.wait(30) or not port:
        proc.kill()
        raise SystemExit(f"probe_daemon: the daemon from {tree} did not start: {lines[-5:]}")
    return proc, port[0], lines


def stop_daemon(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def non_json(lines: list[str]) -> int:
    n = 0
    for line in lines:
        try:
            json.loads(line)
        except ValueError:
            n += bool(line.strip())
    return n


def probe_daemon(tree: Path, requests: int, seed: int, burst: int, rounds: int) -> dict:
    proc, port, err = start_daemon(tree)
    try:
        t = time.monotonic()
        report = fuzz(port, seed=seed, n=requests, workers=8, trickles=4)
        fuzz_s = time.monotonic() - t
        print(f"fuzz done in {fuzz_s:.0f} s: {report.summary()}", file=sys.stderr, flush=True)
        burst_result = burst_health(port, connections=burst, rounds=rounds)
        print(f"burst done: {burst_result}", file=sys.stderr, flush=True)
        status, body = http_get(port, "/metrics")
        motions = json.loads(body)["session"]["motions"] if status == 200 else None
    finally:
        stop_daemon(proc)
        time.sleep(0.2)  # the drain thread reads the last lines
    summary = report.summary()
    summary.update(
        {
            "fuzz_seconds": round(fuzz_s, 1),
            "motions": motions,
            "daemon_stderr_non_json_lines": non_json(err),
        }
    )
    return {"fuzz": summary, "burst": burst_result}


def probe_models(tree: Path, model: Path, workdir: Path) -> dict:
    import onnx  # a train dependency; the loader under test needs only onnxruntime

    proto = onnx.load(str(model))
    meta = json.loads({p.key: p.value for p in proto.metadata_props}["ivs"])
    paths: dict[str, str] = {}
    for name, edit, _field in MODEL_EDITS:
        edited = type(proto)()
        edited.CopyFrom(proto)
        for p in edited.metadata_props:
            if p.key == "ivs":
                p.value = json.dumps(edit(meta))
        path = workdir / f"{name}.onnx"
        onnx.save(edited, str(path))
        paths[str(path)] = name
    fifo = workdir / "fifo.onnx"
    os.mkfifo(fifo)
    empty = workdir / "empty.onnx"
    empty.write_bytes(b"")
    files = {
        str(workdir): "directory",
        "/dev/zero": "device",
        str(fifo): "fifo",
        str(empty): "empty",
    }
    proc = subprocess.run(
        [sys.executable, "-c", LOAD_CHILD, *paths, *files],
        capture_output=True,
        text=True,
        env=_env(tree),
        cwd=tree,
        timeout=600,
    )
    if proc.returncode != 0:
        raise SystemExit(f"probe_daemon: the loader of {tree} failed: {proc.stderr[-500:]}")
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    accepted = [paths[p] for p in paths if results[p] is None]
    return {
        "models_edited": len(paths),
        "silently_accepted": len(accepted),
        "accepted_edits": accepted,
        "bad_paths": {files[p]: results[p] for p in files},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--tree", type=Path, default=HERE, help="checkout whose daemon is probed")
    ap.add_argument("--requests", type=int, default=2400, help="malformed requests (default 2400)")
    ap.add_argument("--seed", type=int, default=20261215, help="generator seed (default 20261215)")
    ap.add_argument("--burst", type=int, default=200, help="connections per burst (default 200)")
    ap.add_argument("--rounds", type=int, default=20, help="bursts (default 20)")
    ap.add_argument(
        "--model",
        type=Path,
        default=HERE / "tests/assets/regress_A_k4.onnx",
        help="model whose metadata is edited (default: the committed regression model)",
    )
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    tree = args.tree.resolve()
    out = {"tree": str(tree)}
    out.update(probe_daemon(tree, args.requests, args.seed, args.burst, args.rounds))
    with tempfile.TemporaryDirectory() as tmp:
        out["models"] = probe_models(tree, args.model, Path(tmp))
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
