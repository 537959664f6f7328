"""Latency of preprocessing + ensemble inference, onnxruntime vs PyTorch eager.

For k = 1, 2, 4, 8 members (the default architecture of ``train.model``) and 1 and 2 threads,
times ``preprocess(frame) -> model(crop)`` over ``--calls`` calls on a rendered 544 x 832 frame
and reports p50 / p99. The ONNX graph is the one ``train.export`` writes (random weights unless
``--run`` points at a trained run, whose architecture and weights are then used for every k it
matches). PyTorch eager runs the same model in the same process as the reference.

    python scripts/bench_infer.py [--calls 500] [--out out/bench_infer.json]

Goal: k = 4 under 10 ms p99 on one thread, k = 8 under 20 ms (the 10 Hz loop's budget, see
docs/DEPLOY.md).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import onnxruntime as ort  # noqa: E402
import torch  # noqa: E402

from deploy.policy.preprocess import PreprocessConfig, preprocess  # noqa: E402
from train.export import export_model  # noqa: E402
from train.model import Ensemble, ModelConfig  # noqa: E402

log = logging.getLogger("bench_infer")

GOALS_MS = {4: 10.0, 8: 20.0}  # p99, one thread, onnxruntime


def make_frame(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A rendered frame with the tool near a peg (sim2d), or a synthetic one without sim2d."""
    try:
        from sim2d import PegWorld, Pose

        w = PegWorld("A", seed=seed)
        peg = np.asarray(w.perceive().pegs[1])
        w.stage.teleport_tool(Pose(float(peg[0]) + 1.5, float(peg[1]) - 1.0, 0.3))
        return w.camera.read().rgb, w.camera.world_to_pixel(peg)
    except Exception as e:  # sim2d missing or changed: any 544 x 832 frame times the same
        log.warning("sim2d frame unavailable (%s); using a synthetic frame", e)
        rng = np.random.default_rng(seed)
        frame = rng.integers(0, 256, (544, 832, 3), dtype=np.uint8)
        return frame, np.array([300.0, 250.0])


def percentiles(ts: list[float]) -> dict[str, float]:
    a = np.asarray(ts) * 1e3
    return {
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "mean_ms": float(a.mean()),
        "max_ms": float(a.max()),
    }


def time_calls(fn: Any, frame: np.ndarray, center: np.ndarray, pre: PreprocessConfig, calls: int,
               warmup: int) -> dict[str, Any]:  # fmt: skip
    """Time ``fn(preprocess(frame))``; also the preprocessing alone."""
    total, prep = [], []
    for i in range(warmup + calls):
        c = center + (i % 5) * 0.3  # a slightly different crop each call
        t0 = time.perf_counter()
        crop = preprocess(frame, c, pre)
        t1 = time.perf_counter()
        fn(crop[None])
        t2 = time.perf_counter()
        if i >= warmup:
            total.append(t2 - t0)
            prep.append(t1 - t0)
    return {**percentiles(total), "preprocess": percentiles(prep), "calls": calls}


def ort_session(model_bytes: bytes, threads: int) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(model_bytes, sess_options=opts, providers=["CPUExecutionProvider"])


def base_model(run: str | None) -> tuple[ModelConfig, dict[str, torch.Tensor] | None]:
    if run is None:
        return ModelConfig(), None
    from train.fit import load_run

    model, _, _ = load_run(run)
    return model.cfg, model.state_dict()


def bench(ks: list[int], threads: list[int], calls: int, torch_calls: int, run: str | None,
          seed: int) -> dict[str, Any]:  # fmt: skip
    frame, center = make_frame(seed)
    cfg0, weights = base_model(run)
    pre = PreprocessConfig(crop_size=cfg0.crop_size)
    sub = np.zeros(1, dtype=np.int64)
    results = []
    for k in ks:
        torch.manual_seed(seed)
        model = Ensemble(replace(cfg0, members=k)).eval()
        if weights is not None and k == cfg0.members:
            model.load_state_dict(weights)
        proto = export_model(model).SerializeToString()
        for n in threads:
            sess = ort_session(proto, n)
            r = time_calls(
                lambda x, s=sess: s.run(None, {"image": x, "subtask": sub}),
                frame, center, pre, calls, warmup=20,
            )  # fmt: skip
            results.append({"k": k, "threads": n, "backend": "onnxruntime", **r})
            log.info(
                "k=%d threads=%d onnxruntime p50 %.2f p99 %.2f ms", k, n, r["p50_ms"], r["p99_ms"]
            )
            torch.set_num_threads(n)

            def eager(x: np.ndarray, m: Ensemble = model, sub_t=torch.from_numpy(sub)) -> None:
                with torch.inference_mode():
                    m(torch.from_numpy(x), sub_t)

            r = time_calls(eager, frame, center, pre, torch_calls, warmup=10)
            results.append({"k": k, "threads": n, "backend": "torch-eager", **r})
            log.info(
                "k=%d threads=%d torch eager p50 %.2f p99 %.2f ms", k, n, r["p50_ms"], r["p99_ms"]
            )
    goals = {}
    for k, limit in GOALS_MS.items():
        row = next((r for r in results if r["k"] == k and r["threads"] == 1
                    and r["backend"] == "onnxruntime"), None)  # fmt: skip
        if row is not None:
            goals[f"k{k}_1thread_p99_under_{limit:g}ms"] = row["p99_ms"] < limit
    return {
        "model": cfg0.to_dict() | {"members": ks},
        "weights": run or "random",
        "frame_shape": list(frame.shape),
        "crop_size": pre.crop_size,
        "results": results,
        "goals": goals,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpu_count": os.cpu_count(),
            "onnxruntime": ort.__version__,
            "torch": torch.__version__,
            "loadavg": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        },
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def print_table(doc: dict[str, Any]) -> None:
    print(f"preprocess + inference, {doc['frame_shape'][1]}x{doc['frame_shape'][0]} frame -> "
          f"{doc['crop_size']} px crop, weights: {doc['weights']}")  # fmt: skip
    print(f"{'k':>2} {'thr':>3} {'backend':<12} {'p50 ms':>8} {'p99 ms':>8} {'mean ms':>8} "
          f"{'prep p50':>9} {'Hz@p99':>7}")  # fmt: skip
    for r in doc["results"]:
        print(f"{r['k']:>2} {r['threads']:>3} {r['backend']:<12} {r['p50_ms']:>8.2f} "
              f"{r['p99_ms']:>8.2f} {r['mean_ms']:>8.2f} {r['preprocess']['p50_ms']:>9.3f} "
              f"{1e3 / r['p99_ms']:>7.0f}")  # fmt: skip
    for name, ok in doc["goals"].items():
        print(f"goal {name}: {'met' if ok else 'MISSED'}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--calls", type=int, default=500, help="timed calls per configuration (>= 500)")
    p.add_argument("--torch-calls", type=int, default=None, help="for eager (default: --calls)")
    p.add_argument("--members", type=str, default="1,2,4,8", help="ensemble sizes")
    p.add_argument("--threads", type=str, default="1,2", help="onnxruntime thread counts")
    p.add_argument("--run", default=None, help="a trained run directory (default: random weights)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random weights")
    p.add_argument("--out", default=str(ROOT / "out" / "bench_infer.json"), help="JSON to write")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    doc = bench(
        [int(v) for v in a.members.split(",")],
        [int(v) for v in a.threads.split(",")],
        a.calls,
        a.torch_calls or a.calls,
        a.run,
        a.seed,
    )
    print_table(doc)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
