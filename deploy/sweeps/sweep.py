"""Evaluation sweeps: a grid of eval cells, each trial run exactly once, resumable, on one
machine's process pool (``local``) or on a Ray cluster (``ray``, ``deploy.sweeps.ray_engine``).

Contract:

- A cell's *key* is a hash of what decides its trials: the cell's settings with every file
  replaced by the digest of its bytes (profile, model, calibration, camera, registration), and
  the digest of the code that runs a trial (``deploy`` and ``sim2d`` sources). Trial ``i`` of a
  cell runs on seed ``cell.seed + i`` and its outcome is a function of (key, seed) alone, so
  both engines, any number of workers and any chunking give the same per-trial outcomes.
- Trials are run in chunks of a few seeds of one cell; each finished chunk is stored at once
  (``deploy.sweeps.store``). A sweep started again on the same folder reruns only the trials it
  does not find; a changed model changes the key of its cells only, so only they run again.
  Raising ``trials`` reuses the trials already run.
- The cell summaries are ``ivs-deploy eval``'s (``deploy.trials.eval.summarize_cell``);
  ``wall_time_s`` of a cell is the sum of its trials' wall times.

Outputs in the sweep folder: ``trials.csv``/``.parquet`` (one row per trial), ``cells.csv``/
``.parquet`` (one row per cell), ``cells.json`` (eval's full summary per cell), ``sweep.png``
and ``sweep.json`` (what ran, where, how long). docs/SWEEP.md describes the spec and the outputs.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from deploy.sweeps.chunks import CellResult, Chunk, SweepResult, code_digest, run_chunk
from deploy.sweeps.spec import Cell, SpecError, SweepSpec, expand, file_fields
from deploy.sweeps.store import TrialStore, atomic_write, lock, plain
from deploy.trials.eval import EvalConfig, file_digest, provenance, summarize_cell
from deploy.trials.trial import TrialResult

log = logging.getLogger(__name__)

ENGINES = ("local", "ray")


@dataclass(frozen=True)
class SweepConfig:
    """One sweep run."""

    spec: SweepSpec
    out: Path  # the sweep folder (finished trials, tables, plot)
    engine: str = "local"  # "local" (this machine's process pool) | "ray"
    address: str | None = None  # ray: cluster address ("auto" = `ray start` here; None = private)
    workers: int = 0  # parallel chunks (0 = all cores: this machine's, or the Ray cluster's)
    chunk: int = 5  # trials per task (the unit of work and of what a kill can lose)
    progress: bool = True  # a progress bar over the whole grid (stderr)
    plot: bool = True  # write sweep.png (needs matplotlib)

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ValueError(f"SweepConfig.engine must be one of {ENGINES}, got {self.engine!r}")
        if self.address is not None and self.engine != "ray":
            raise ValueError("SweepConfig.address applies to the ray engine only")
        for name, lo in (("workers", 0), ("chunk", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"SweepConfig.{name} must be an integer >= {lo}, got {v!r}")


# --- keys --------------------------------------------------------------------------------------
def cell_key(cfg: EvalConfig, prov: dict, code: str) -> str:
    """The content hash of a cell: its settings, its files' digests and the code digest."""
    content = {
        k: v
        for k, v in asdict(cfg).items()
        if k not in ("trials", "seed", "workers", *file_fields(cfg))
    }
    content["files"] = {k: file_digest(v) for k, v in file_fields(cfg).items()}
    content["profile"] = prov["profile"].get("digest")
    content["perception_resolved"] = prov["perception"]
    model = prov.get("model")
    if model:  # the members, omega and kappa actually used (defaults resolved)
        content["query"] = [model["k"], model["omega"], model["kappa"]]
    content["code"] = code
    text = json.dumps(plain(content), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class PlannedCell:
    cell: Cell
    cfg: EvalConfig
    prov: dict
    key: str


def plan(spec: SweepSpec, out: Path) -> list[PlannedCell]:
    """Expand the spec and check every cell (profiles, models, ensemble sizes) before any trial
    runs; an error names the cell."""
    code = code_digest()
    planned = []
    for cell in expand(spec, out / "profiles"):
        cfg = cell.eval_config()
        for name, path in file_fields(cfg).items():
            if not Path(path).is_file():
                raise SpecError(
                    f"{spec.path}: [[grid]] {cell.grid!r}: {name}: {path}: no such file"
                )
        try:
            prov = provenance(cfg)
        except (ValueError, OSError) as e:
            raise SpecError(f"{spec.path}: [[grid]] {cell.grid!r}, cell {cell.label!r}: {e}") from e
        planned.append(PlannedCell(cell, cfg, prov, cell_key(cfg, prov, code)))
    return planned


# --- running -----------------------------------------------------------------------------------
def _init_worker(level: int) -> None:
    """Workers log at the parent's level and leave Ctrl-C to the parent (the terminal sends
    SIGINT to the whole process group): the parent keeps what finished and ends the pool."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger().setLevel(level)


def run_local(chunks: list[Chunk], workers: int, on_done: Callable[[dict], None]) -> None:
    """Run ``chunks`` on this machine: in this process for one worker, else a spawn pool.
    ``on_done`` runs here, in this process, for each chunk as it finishes. An exception (Ctrl-C
    included) terminates the pool at once: the chunks in flight are lost, every chunk already
    handed to ``on_done`` is kept (a rerun resumes from them)."""
    if workers <= 1:
        for c in chunks:
            on_done(run_chunk(c))
        return
    import multiprocessing as mp

    level = logging.getLogger().getEffectiveLevel()
    ctx = mp.get_context("spawn")  # onnxruntime does not survive a fork
    with ctx.Pool(workers, initializer=_init_worker, initargs=(level,)) as pool:
        for res in pool.imap_unordered(run_chunk, chunks):
            on_done(res)  # leaving the block terminates the pool (no wait for running chunks)


def _chunks(planned: list[PlannedCell], done: dict[str, dict], size: int, code: str) -> list[Chunk]:
    out = []
    for p in planned:
        todo = [s for s in p.cell.seeds if s not in done[p.key]]
        for i in range(0, len(todo), size):
            out.append(Chunk(p.key, p.cfg, tuple(todo[i : i + size]), code))
    return out


def run_sweep(cfg: SweepConfig) -> SweepResult:
    """Run every missing trial of the spec into ``cfg.out`` and write the tables and the plot."""
    t0 = time.perf_counter()
    out = Path(cfg.out)
    with lock(out):
        planned = plan(cfg.spec, out)
        store = TrialStore(out)
        done = {p.key: store.load(p.key) for p in planned}
        wanted = {p.key: set(p.cell.seeds) for p in planned}
        reused = sum(len(wanted[k] & set(d)) for k, d in done.items())
        total = sum(len(w) for w in wanted.values())
        chunks = _chunks(planned, done, cfg.chunk, code_digest())
        workers = cfg.workers or (os.cpu_count() or 1)
        log.info(
            "sweep %s: %d cells, %d trials (%d found in %s), %d chunks on %s",
            cfg.spec.name, len(planned), total, reused, out, len(chunks), cfg.engine,
        )  # fmt: skip
        bar = None
        if cfg.progress:
            from tqdm import tqdm

            bar = tqdm(total=total, initial=reused, desc=f"sweep {cfg.spec.name}", unit="trial")
        ran: dict[str, int] = {p.key: 0 for p in planned}

        def on_done(res: dict) -> None:
            store.write(res["key"], res["records"])
            for rec in res["records"]:
                done[res["key"]][int(rec["seed"])] = rec
            ran[res["key"]] += len(res["records"])
            if bar:
                bar.update(len(res["records"]))

        t_run = time.perf_counter()
        try:
            if chunks and cfg.engine == "ray":
                from deploy.sweeps.ray_engine import run_ray

                workers = run_ray(chunks, cfg.address, cfg.workers, on_done)
            elif chunks:
                run_local(chunks, min(workers, len(chunks)), on_done)
        finally:
            if bar:
                bar.close()
        run_s = time.perf_counter() - t_run
        cells = [_cell_result(p, done[p.key], ran[p.key]) for p in planned]
        result = SweepResult(cells, sum(ran.values()), reused, 0.0, run_s, cfg.engine, workers)
        from deploy.sweeps.tables import write_outputs

        result.outputs = write_outputs(cfg.spec, result, out, plot=cfg.plot)
        result.wall_s = time.perf_counter() - t0
        atomic_write(out / "sweep.json", json.dumps(_manifest(cfg, result), indent=2) + "\n")
    return result


def _cell_result(p: PlannedCell, stored: dict[int, dict], ran: int) -> CellResult:
    records = [stored[s] for s in p.cell.seeds]
    results = [(TrialResult.from_dict(r["trial"]), r["probes"]) for r in records]
    wall = float(sum(r["wall_s"] for r in records))
    summary = summarize_cell(p.cfg, results, wall, p.prov)
    summary["sweep"] = {"cell": p.cell.label, "key": p.key}
    return CellResult(p.cell, p.key, summary, [r[0] for r in results], records, ran)


def _manifest(cfg: SweepConfig, result: SweepResult) -> dict:
    from deploy.core.conventions import version_string

    spec = cfg.spec
    return {
        "spec": {"name": spec.name, "path": spec.path, "description": spec.description,
                 "trials": spec.trials, "seed": spec.seed},
        "code_version": version_string("ivs"),
        "code_digest": code_digest(),
        "chunk": cfg.chunk,
        "address": cfg.address,
        **result.to_dict(),
    }  # fmt: skip
