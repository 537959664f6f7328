"""Entry functions of the collection tool: one config in, a session summary out.

- `record_sim(SimRecordConfig)`: the whole protocol on the simulator with the scripted supervisor.
- `record_teleop(TeleopConfig)`: the interactive tool, keyboard on the simulator or the surgeon
  console on the dVRK.

The CLI (``ivs-collect sim`` / ``ivs-collect teleop``) only builds these configs.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from collect.operators import (
    ConsoleRecorder,
    KeyboardTeleop,
    KeySource,
    ScriptedSupervisor,
    SupervisorConfig,
    TerminalKeys,
)
from collect.protocol import (
    ProtocolConfig,
    Scene,
    SessionResult,
    Trial,
    Verdict,
    pending,
    progress_text,
    run_protocol,
)
from collect.schema import StoreError
from collect.store import DemoWriter, store_size_bytes
from deploy.core.interfaces import Camera, Clock
from deploy.vision.camera import CameraConfig, load_camera_config, open_camera

if TYPE_CHECKING:
    from collect.dvrk_backend import DvrkRecorderConfig
    from collect.sim_backend import SimStageConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimRecordConfig:
    """A scripted-supervisor collection on the simulator."""

    out: Path  # the demo store (created or resumed)
    instrument: str = "A"  # shipped profile name or path to a profile TOML
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)
    stage: SimStageConfig | None = None  # None = defaults
    durable: bool = False  # fsync each commit (a simulated dataset can be regenerated)
    progress: bool = True  # show a progress bar
    allow_mixed: bool = False  # resume a store recorded with another instrument


@dataclass(frozen=True)
class TeleopConfig:
    """An interactive collection."""

    out: Path
    backend: str = "sim"  # "sim" (keyboard moves the simulated tool) | "dvrk" (console moves it)
    instrument: str = "A"  # sim: profile; dvrk: the instrument id written into the store
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    user: str | None = None  # operator name in the store (default: $USER)
    step_mm: float = 0.5  # sim: one key press moves this far
    view_png: Path | None = Path("ivs-view.png")  # sim: the newest frame, for any image viewer
    durable: bool = True  # human demonstrations are precious: fsync every commit
    dvrk: DvrkRecorderConfig | None = None  # None = defaults
    camera: str = "opencv:0"  # dvrk: KIND:SOURCE, see deploy.vision.camera.open_camera
    camera_config: Path | None = None  # dvrk: TOML/JSON with the camera's world->pixel affine
    realtime: bool = True  # sim: pace the simulation to the wall clock (tests turn it off)
    allow_mixed: bool = False  # resume a store recorded with another instrument
    dry_run: bool = False  # dvrk: record from deploy.robot.fake_dvrk.FakeDvrk instead of the arm


@dataclass
class _Stats:
    """Ground-truth quality of scripted demonstrations: where they ended, would they work."""

    end_error: dict[str, list[float]] = field(default_factory=lambda: {"pick": [], "place": []})
    success: dict[str, list[bool]] = field(default_factory=lambda: {"pick": [], "place": []})

    def summary(self) -> dict[str, Any]:
        out = {}
        for s, errs in self.end_error.items():
            if errs:
                e = np.asarray(errs)
                out[s] = {
                    "end_error_mean_mm": float(e.mean()),
                    "end_error_p95_mm": float(np.percentile(e, 95)),
                    "would_succeed": float(np.mean(self.success[s])),
                }
        return out


def record_sim(cfg: SimRecordConfig) -> dict[str, Any]:
    """Run the protocol with the scripted supervisor until the store holds every trial."""
    import sim2d
    from collect.sim_backend import SimBackend, SimStageConfig

    world = sim2d.PegWorld(instrument=cfg.instrument, seed=cfg.protocol.seed)
    backend = SimBackend(
        world, cfg.stage or SimStageConfig(), instrument=_instrument_name(cfg.instrument),
        fps=cfg.protocol.fps,
    )  # fmt: skip
    check_instrument(cfg.out, backend.instrument, cfg.allow_mixed)
    operator = ScriptedSupervisor(cfg.supervisor)
    stats = _Stats()
    t0 = time.monotonic()
    with DemoWriter.open(cfg.out, attrs=backend.store_attrs(), durable=cfg.durable) as w:
        bar = _bar(cfg, w)

        def done(trial: Trial, verdict: Verdict, frames: int) -> None:
            if verdict == Verdict.ACCEPT:
                stats.end_error[trial.subtask].append(float(np.linalg.norm(backend.truth_error())))
                stats.success[trial.subtask].append(backend.would_succeed())
                if bar is not None:
                    bar.update(1)

        result = run_protocol(cfg.protocol, backend, operator, w, on_done=done)
        if bar is not None:
            bar.close()
        counts = w.counts()
    summary = _summary(cfg.out, result, time.monotonic() - t0)
    summary["supervisor"] = stats.summary()
    summary["progress"] = progress_text(counts, cfg.protocol)
    log.debug("collection: %s", {k: v for k, v in summary.items() if k != "progress"})
    return summary


def check_instrument(store: Path, instrument: str, allow_mixed: bool = False) -> None:
    """Refuse to resume a store whose episodes were recorded with another instrument: a policy
    fitted on a mix learns neither instrument's errors (pass ``allow_mixed`` to do it anyway)."""
    if allow_mixed or not Path(store).exists():
        return
    from collect.store import DemoReader

    try:
        recorded = set(DemoReader(store).meta.get("instrument", []))
    except StoreError:
        return  # not a store yet (or damaged): DemoWriter.open decides
    others = sorted(recorded - {instrument})
    if others:
        raise ValueError(
            f"{store} holds demonstrations of instrument {', '.join(others)}, not {instrument!r}: "
            "record into another store, or pass --allow-mixed to mix them"
        )


def _instrument_name(instrument: str) -> str:
    return Path(instrument).stem if instrument.endswith(".toml") else instrument


def _bar(cfg: SimRecordConfig, w: DemoWriter) -> Any:
    if not cfg.progress:
        return None
    from tqdm import tqdm

    todo = len(pending(w.counts(), cfg.protocol))
    return tqdm(
        total=cfg.protocol.total, initial=cfg.protocol.total - todo, unit="demo", file=sys.stderr
    )


def _summary(path: Path, result: SessionResult, wall_s: float) -> dict[str, Any]:
    from collect.store import DemoReader

    r = DemoReader(path)
    ends = r.episode_ends
    lengths = np.diff(np.concatenate([[0], ends]))
    frames = {s: 0 for s in ("pick", "place")}
    for s, n in zip(r.meta["subtask"], lengths.tolist(), strict=True):
        frames[s] += n
    return {
        "store": str(path),
        "session": result.to_dict(),
        "episodes": len(r),
        "frames": frames,
        "size_bytes": store_size_bytes(path),
        "wall_s": wall_s,
        "fingerprint": r.fingerprint(),
    }


def record_teleop(
    cfg: TeleopConfig, keys: KeySource | None = None, out: TextIO | None = None,
    modules: Any = None, camera: Camera | None = None, clock: Clock | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Interactive collection. ``keys`` defaults to the terminal (raw mode); tests inject keys,
    and for the dVRK a fake crtk/dvrk (``modules``), camera and clock."""
    out = out if out is not None else sys.stderr
    t0 = time.monotonic()
    with contextlib.ExitStack() as stack:
        if keys is None:
            keys = stack.enter_context(TerminalKeys())
        if cfg.backend == "sim":
            import sim2d
            from collect.sim_backend import SimBackend

            world = sim2d.PegWorld(instrument=cfg.instrument, seed=cfg.protocol.seed)
            backend: Any = SimBackend(
                world, realtime=cfg.realtime, instrument=_instrument_name(cfg.instrument),
                fps=cfg.protocol.fps,
            )  # fmt: skip
            operator: Any = KeyboardTeleop(keys, user=cfg.user, step_mm=cfg.step_mm,
                                           view_png=cfg.view_png, out=out)  # fmt: skip
            if cfg.view_png:
                print(f"open {Path(cfg.view_png).resolve()} in an image viewer to see the scene",
                      file=out)  # fmt: skip
        elif cfg.backend == "dvrk":
            from collect.dvrk_backend import DvrkBackend, DvrkRecorderConfig

            dcfg = cfg.dvrk or DvrkRecorderConfig(instrument=cfg.instrument)
            if modules is None and cfg.dry_run:
                from deploy.robot.fake_dvrk import FakeDvrk

                modules = FakeDvrk(convention="tuple")
            cam = camera if camera is not None else stack.enter_context(_open_camera(cfg))
            backend = stack.enter_context(DvrkBackend(dcfg, cam, modules=modules, clock=clock))
            operator = ConsoleRecorder(keys, user=cfg.user, out=out)
        else:
            raise ValueError(f"unknown backend {cfg.backend!r} (sim or dvrk)")
        check_instrument(cfg.out, backend.instrument, cfg.allow_mixed)
        with DemoWriter.open(cfg.out, attrs=backend.store_attrs(), durable=cfg.durable) as w:

            def started(trial: Trial, scene: Scene) -> None:
                print(progress_text(w.counts(), cfg.protocol), file=out)
                redo = f" redo {trial.attempt}" if trial.attempt else ""
                print(f"[{trial.subtask} peg {trial.peg} rep {trial.rep + 1}/{cfg.protocol.reps}"
                      f"{redo}] {scene.description}", file=out, flush=True)  # fmt: skip

            result = run_protocol(cfg.protocol, backend, operator, w, on_start=started)
            print(progress_text(w.counts(), cfg.protocol), file=out, flush=True)
    return _summary(cfg.out, result, time.monotonic() - t0)


def _open_camera(cfg: TeleopConfig) -> Camera:
    """The dVRK recorder's camera from its ``KIND:SOURCE`` spec (``deploy.vision.camera.open_camera``)."""
    ccfg = load_camera_config(cfg.camera_config) if cfg.camera_config else CameraConfig()
    return open_camera(cfg.camera, ccfg)
