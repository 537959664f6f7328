"""Measure the store's image compression and write speed on full-size frames.

``ivs-collect bench`` runs it: a codec comparison on rendered-like 480x768 frames (or frames from
the simulator with ``--source sim``), then episodes written through `DemoWriter` with the codec
the store uses, reporting bytes per frame on disk and commit milliseconds per frame.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from collect.store import RGB_CODEC, DemoReader, DemoWriter, store_size_bytes
from collect.synthetic import rendered_like_frame, store_attrs

log = logging.getLogger(__name__)

CANDIDATES = [
    ("lz4", 5, 0),
    ("lz4", 5, 2),
    ("zstd", 1, 0),
    ("zstd", 1, 2),
    ("zstd", 2, 0),
    ("zstd", 2, 2),
    ("zstd", 3, 2),
]
"""(cname, clevel, shuffle) with shuffle 0 = none, 1 = byte, 2 = bit."""


def sim_frames(count: int, seed: int) -> list[np.ndarray]:
    """Frames from the simulator's camera, one scene per frame."""
    import sim2d  # optional: only for --source sim

    world = sim2d.PegWorld(instrument="A", seed=seed)
    frames = []
    for i in range(count):
        world.reset(seed=seed + i)
        frames.append(np.asarray(world.camera.read().rgb))
    return frames


def codec_table(frames: list[np.ndarray]) -> list[dict[str, Any]]:
    """Compression ratio and encode/decode ms per frame for each candidate codec."""
    import numcodecs

    rows = []
    raw = frames[0].nbytes
    for cname, clevel, shuffle in CANDIDATES:
        codec = numcodecs.Blosc(cname=cname, clevel=clevel, shuffle=shuffle)
        t0 = time.perf_counter()
        enc = [codec.encode(f) for f in frames]
        t1 = time.perf_counter()
        for e in enc:
            codec.decode(e)
        t2 = time.perf_counter()
        rows.append(
            {
                "codec": f"blosc {cname} L{clevel} {('noshuffle', 'shuffle', 'bitshuffle')[shuffle]}",
                "ratio": raw / float(np.mean([len(e) for e in enc])),
                "encode_ms": (t1 - t0) / len(frames) * 1e3,
                "decode_ms": (t2 - t1) / len(frames) * 1e3,
            }
        )
    return rows


def write_bench(
    frames: list[np.ndarray], episodes: int, frames_per_episode: int, durable: bool
) -> dict[str, Any]:
    """Write episodes of full-size frames into a temporary store; bytes and ms per frame."""
    h, w = frames[0].shape[:2]
    tmp = Path(tempfile.mkdtemp(prefix="ivs-bench-"))
    try:
        path = tmp / "store"
        commit_s = 0.0
        with DemoWriter.open(path, attrs=store_attrs(w, h), durable=durable) as wr:
            for e in range(episodes):
                wr.begin_episode(
                    {"subtask": "pick", "peg": e % 12, "peg_px": (100.0, 100.0),
                     "instrument": "bench", "operator": "bench"}
                )  # fmt: skip
                for i in range(frames_per_episode):
                    wr.add_frame(
                        rgb=frames[(e * frames_per_episode + i) % len(frames)],
                        encoder_xy=(float(i), 0.0), roll=0.0, jaw_open=0, t=0.2 * i,
                    )  # fmt: skip
                t0 = time.perf_counter()
                wr.commit_episode()
                commit_s += time.perf_counter() - t0
        n = episodes * frames_per_episode
        t0 = time.perf_counter()
        r = DemoReader(path)
        for i in range(len(r)):
            r.episode(i)
        read_s = time.perf_counter() - t0
        size = store_size_bytes(path)
        return {
            "durable": durable,
            "frames": n,
            "frame_shape": list(frames[0].shape),
            "bytes_per_frame": size / n,
            "raw_bytes_per_frame": frames[0].nbytes,
            "ratio": frames[0].nbytes * n / size,
            "write_ms_per_frame": commit_s / n * 1e3,
            "read_ms_per_frame": read_s / n * 1e3,
            "rgb_codec": RGB_CODEC.get_config(),
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def run_bench(
    source: str = "synthetic",
    count: int = 24,
    episodes: int = 10,
    frames_per_episode: int = 12,
    seed: int = 0,
) -> dict[str, Any]:
    """The whole benchmark; returns a JSON-able dict."""
    if source == "sim":
        frames = sim_frames(count, seed)
    else:
        rng = np.random.default_rng(seed)
        frames = [rendered_like_frame(rng) for _ in range(count)]
    return {
        "source": source,
        "codecs": codec_table(frames),
        "write": [write_bench(frames, episodes, frames_per_episode, d) for d in (False, True)],
    }


def format_bench(result: dict[str, Any]) -> str:
    """Human-readable tables of `run_bench`'s result."""
    lines = [
        f"frames: {result['source']}",
        "",
        f"{'codec':34} {'ratio':>6} {'enc ms':>7} {'dec ms':>7}",
    ]
    for r in result["codecs"]:
        lines.append(
            f"{r['codec']:34} {r['ratio']:6.2f} {r['encode_ms']:7.2f} {r['decode_ms']:7.2f}"
        )
    lines.append("")
    for w in result["write"]:
        lines.append(
            f"DemoWriter durable={w['durable']!s:5}: {w['frames']} frames {w['frame_shape']},"
            f" {w['bytes_per_frame'] / 1e6:.3f} MB/frame on disk (ratio {w['ratio']:.2f}),"
            f" write {w['write_ms_per_frame']:.1f} ms/frame, read {w['read_ms_per_frame']:.1f} ms/frame"
        )
    return "\n".join(lines)
