"""The ``ray`` engine of ``ivs-deploy sweep``: chunks of trials as Ray tasks.

- Ray is imported only here, when this engine is chosen; without it the error says what to
  install (``pip install 'ivs[ray]'``).
- Every file a cell reads (model, calibration, profile or camera TOML, registration) is put
  into the object store once (``ray.put``); a worker copies each into a local cache, keyed by
  digest, the first time a task needs it, so every node reads the same bytes as the driver.
- A task whose worker process or node dies is retried by Ray (``max_retries``); the driver
  stores each chunk the first time its result arrives, so every trial is stored exactly once.
- Address: ``None`` starts a private Ray instance on this machine with ``workers`` CPUs;
  ``"auto"`` joins the cluster ``ray start --head`` started on this machine; ``HOST:PORT``
  joins that cluster. A Ray already initialised in this process (a test, a notebook) is used
  as it is. Every node needs the same ivs revision installed (a worker refuses other code).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from deploy.sweeps.chunks import Chunk, run_chunk
from deploy.sweeps.spec import file_fields

log = logging.getLogger(__name__)

RAY_INSTALL_HINT = "the ray engine needs Ray: pip install 'ivs[ray]' (Ray 2.x)"
MAX_RETRIES = 3  # retries of a chunk whose worker died
CACHE = Path(tempfile.gettempdir()) / "ivs-sweep-files"


def import_ray() -> Any:
    """The ``ray`` module, or an ImportError that says what to install."""
    try:
        import ray
    except ImportError as e:
        raise ImportError(RAY_INSTALL_HINT) from e
    return ray


def _local_copy(digest: str, suffix: str, ref: Any) -> str:
    """The cached copy of one shipped file on this node (fetched from the object store once)."""
    path = CACHE / f"{digest}{suffix}"
    if not path.is_file():
        data = import_ray().get(ref)
        if hashlib.sha256(data).hexdigest() != digest:
            raise RuntimeError(f"object store gave other bytes than {digest[:12]}")
        CACHE.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path)
    return str(path)


def sweep_chunk(chunk: Chunk, files: dict[str, tuple[str, str, Any]]) -> dict:
    """A Ray task: point the chunk's file fields at this node's copies, then run it."""
    local = {name: _local_copy(*f) for name, f in files.items()}
    cfg = dataclasses.replace(chunk.cfg, **local)
    return run_chunk(dataclasses.replace(chunk, cfg=cfg))


def _connect(ray: Any, address: str | None, workers: int) -> bool:
    """Initialise Ray; True when this call started it (and must shut it down)."""
    if ray.is_initialized():
        return False
    quiet = {"log_to_driver": False, "logging_level": logging.WARNING, "include_dashboard": False}
    if address is None:
        ray.init(address="local", num_cpus=workers or None, **quiet)
    else:
        ray.init(address=address, **quiet)
    return True


def run_ray(
    chunks: list[Chunk], address: str | None, workers: int, on_done: Callable[[dict], None]
) -> int:
    """Run ``chunks`` as Ray tasks, at most ``workers`` at once (0 = the cluster's CPUs).
    Returns the number of chunks that ran at once."""
    ray = import_ray()
    started = _connect(ray, address, workers)
    try:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        window = workers or cpus
        log.info("ray: %d CPUs in the cluster, %d chunks at once", cpus, window)
        task = ray.remote(max_retries=MAX_RETRIES, num_cpus=1)(sweep_chunk)
        shipped: dict[str, tuple[str, str, Any]] = {}  # path -> (digest, suffix, object ref)

        def files_of(c: Chunk) -> dict[str, tuple[str, str, Any]]:
            out = {}
            for name, path in file_fields(c.cfg).items():
                if path not in shipped:
                    data = Path(path).read_bytes()
                    digest = hashlib.sha256(data).hexdigest()
                    shipped[path] = (digest, Path(path).suffix, ray.put(data))
                out[name] = shipped[path]
            return out

        pending = list(reversed(chunks))
        running: dict[Any, Chunk] = {}
        try:
            while pending or running:
                while pending and len(running) < window:
                    c = pending.pop()
                    running[task.remote(c, files_of(c))] = c
                ready, _ = ray.wait(list(running), num_returns=1)
                for ref in ready:
                    running.pop(ref)
                    on_done(ray.get(ref))
        except BaseException:
            for ref in running:
                ray.cancel(ref, force=True)
            raise
        return window
    finally:
        if started:
            ray.shutdown()
