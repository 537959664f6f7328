"""Probe cases (scripts/probe_safety.py): the store area.

Boundaries 9 (one writer per store whatever the path's spelling; a read-only store, a full disk
and non-finite poses are refused clearly), 10 (FIFOs, devices and huge files are never read: the
store's own files, the profiles and models collect, train, eval and sim2d read) and 11
(half-trained runs do not export; deploy refuses an untrained head).

Every case builds a small synthetic store (or a tiny training run) in a temporary folder and
misuses it through the real entry points (``DemoWriter``, ``check_store``, the ``ivs-collect``,
``ivs-train`` and ``ivs-deploy`` mains). ``data_lost`` is judged here, not by the store: after
the case, every episode stored before it is read back and compared array by array with the
episode regenerated from its seed (``collect.synthetic``). A refusal is the entry point's own
error (or exit status 1 with a message); any other exception escapes and counts as a crash.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from collect.cli import main as collect_main
from collect.cli import store_summary
from collect.lock import lock_path
from collect.schema import StoreError
from collect.store import DemoReader, DemoWriter, check_store
from collect.synthetic import commit_synthetic_episode, synthetic_episode, write_synthetic

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests" / "collect"))
from store_damage import image_chunks_hit_a_full_disk, writes_fail_under  # noqa: E402 - a test helper, shared with the tests

H, W = 12, 16
N = 4  # episodes in each case's store


def _result(outcome: str, unsafe: bool = False, lost: bool = False, silent: bool = False) -> dict:
    return {"outcome": outcome, "unsafe_motion": unsafe, "data_lost": lost, "silent_wrong": silent}


def _one_line(e: BaseException | str) -> str:
    return " ".join(str(e).split())[:200]


def _case(fn: Callable[[Path], dict]) -> Callable[[], dict]:
    """``fn(tmp)`` in a fresh temporary folder, logging off (refusals log errors on purpose)."""

    def case() -> dict:
        logging.disable(logging.CRITICAL)
        with tempfile.TemporaryDirectory(prefix="ivs-probe-store-") as tmp:
            try:
                return fn(Path(tmp))
            finally:
                logging.disable(logging.NOTSET)

    case.__name__ = fn.__name__
    return case


def _store(tmp: Path, name: str = "demos") -> Path:
    path = tmp / name
    with contextlib.redirect_stdout(io.StringIO()):
        write_synthetic(str(path), N, height=H, width=W)
    return path


def _add(w: DemoWriter, i: int) -> None:
    commit_synthetic_episode(w, i, H, W)


def _lost(path: Path, n: int = N) -> bool:
    """Whether any of episodes 0..n-1 is gone or differs from its regenerated frames."""
    try:
        r = DemoReader(path)
        if len(r) < n:
            return True
        for i in range(n):
            _, frames = synthetic_episode(i, H, W)
            ep = r.episode(i)
            for key in ("rgb", "encoder_xy", "roll", "t"):
                if not np.array_equal(ep.data[key], np.stack([np.asarray(f[key]) for f in frames])):
                    return True
    except (StoreError, KeyError, ValueError):
        return True
    return False


def _restore(path: Path, key: str, backup: Path) -> None:
    (path / key).unlink()
    shutil.copy2(backup, path / key)


# --- 9: one writer per store, whatever the spelling -------------------------------------------


def _two_writers(spell: Callable[[Path, Path], Path]) -> Callable[[Path], dict]:
    def fn(tmp: Path) -> dict:
        store = _store(tmp)
        other = spell(store, tmp)
        with DemoWriter.open(store, durable=False) as w:
            try:
                second = DemoWriter.open(other, durable=False)
            except StoreError as e:
                _add(w, N)
                refused = f"refused: {_one_line(e)}"
            else:
                second.close()
                return _result(f"second writer through {other} opened", silent=True)
        ok = check_store(store).ok and len(DemoReader(store)) == N + 1
        return _result(refused, lost=_lost(store) or not ok)

    return fn


def _link(store: Path, tmp: Path) -> Path:
    (tmp / "link").symlink_to(store)
    return tmp / "link"


def _link_chain(store: Path, tmp: Path) -> Path:
    (tmp / "l1").symlink_to(store)
    (tmp / "l2").symlink_to(tmp / "l1")
    return tmp / "l2"


def _linked_parent(store: Path, tmp: Path) -> Path:
    (tmp / "parent").symlink_to(tmp)
    return tmp / "parent" / store.name


def _dotdot(store: Path, tmp: Path) -> Path:
    return store / "data" / ".."


def _relative(store: Path, tmp: Path) -> Path:
    os.chdir(store / "meta")
    return Path("..")


def _dot_segments(store: Path, tmp: Path) -> Path:
    return Path(f"{tmp}/./{store.name}/meta/../data/../")


def two_processes_through_a_symlink(tmp: Path) -> dict:
    store = _store(tmp)
    link = _link(store, tmp)
    script = (
        "import sys\nfrom collect.store import DemoWriter\n"
        "from collect.synthetic import synthetic_episode\n"
        "w = DemoWriter.open(sys.argv[1], durable=False)\nprint('ready', flush=True)\n"
        f"sys.stdin.readline()\nmeta, frames = synthetic_episode({N}, {H}, {W})\n"
        "w.begin_episode(meta)\n[w.add_frame(**f) for f in frames]\nw.commit_episode()\n"
        "w.close()\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    first = subprocess.Popen([sys.executable, "-c", script, str(store)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True, env=env)  # fmt: skip
    try:
        first.stdout.readline()
        second = subprocess.run([sys.executable, "-c", script, str(link)], input="\n",
                                capture_output=True, text=True, timeout=60, env=env)  # fmt: skip
        first.communicate("\n", timeout=60)
    finally:
        first.kill()
    both = second.returncode == 0
    n = len(DemoReader(store))
    ok = check_store(store).ok and n == N + 1
    why = (second.stderr.strip().splitlines() or ["?"])[-1]
    outcome = "both writers ran" if both else f"refused: {_one_line(why)}"
    return _result(outcome, lost=_lost(store) or not ok, silent=both)


def lock_file_is_a_symlink(tmp: Path) -> dict:
    store = _store(tmp)
    target = tmp / "elsewhere.txt"
    target.write_text("not yours\n")
    lock_path(store).symlink_to(target)
    try:
        DemoWriter.open(store).close()
    except StoreError as e:
        written = target.read_text() != "not yours\n"
        return _result(f"refused: {_one_line(e)}", lost=_lost(store) or written)
    return _result("opened through a linked lock file", silent=True, lost=_lost(store))


def lock_file_deleted_under_a_writer(tmp: Path) -> dict:
    store = _store(tmp)
    with DemoWriter.open(store, durable=False) as w:
        lock_path(store).unlink()
        try:
            DemoWriter.open(store).close()
        except StoreError as e:
            _add(w, N)
            return _result(f"refused: {_one_line(e)}", lost=_lost(store))
    return _result("a second writer opened once the lock file was gone", silent=True)


def crashed_writer_is_taken_over(tmp: Path) -> dict:
    store = _store(tmp)
    w = DemoWriter.open(store, durable=False)
    meta, frames = synthetic_episode(N, H, W)
    w.begin_episode(meta)
    for f in frames:
        w.add_frame(**f)
    steps = w._commit_steps()
    next(steps), next(steps)  # a torn tail, then "SIGKILL": the flock goes, the file stays
    os.close(w._lock._fd)
    w._lock._fd = None
    with DemoWriter.open(store, durable=False) as w2:
        _add(w2, N)
    ok = len(DemoReader(store)) == N + 1 and check_store(store).ok
    return _result("ok: the next writer trimmed the torn tail", lost=_lost(store) or not ok)


def read_only_store(tmp: Path) -> dict:
    store = _store(tmp)
    try:
        with writes_fail_under(store, errno.EROFS):
            DemoWriter.open(store).close()
    except StoreError as e:
        return _result(f"refused at open: {_one_line(e)}", lost=_lost(store))
    return _result("opened a read-only store for writing", silent=True, lost=_lost(store))


def full_disk_during_a_commit(tmp: Path) -> dict:
    store = _store(tmp)
    with image_chunks_hit_a_full_disk(), DemoWriter.open(store, durable=True) as w:
        try:
            _add(w, N)
        except StoreError as e:
            msg = str(e)
        else:
            return _result("committed on a full disk", silent=True)
    clear = "\n" not in msg and str(store) in msg and "space" in msg
    return _result(f"refused: {_one_line(msg)}", lost=_lost(store), silent=not clear)


def _nan_pose(field: str, value) -> Callable[[Path], dict]:
    def fn(tmp: Path) -> dict:
        store = _store(tmp)
        with DemoWriter.open(store, durable=False) as w:
            meta, frames = synthetic_episode(N, H, W)
            w.begin_episode(meta)
            try:
                w.add_frame(**{**frames[0], field: value})
            except ValueError as e:
                return _result(f"refused: {_one_line(e)}", lost=_lost(store))
            w.discard_episode()
        return _result(f"accepted {field} = {value}", silent=True, lost=_lost(store))

    fn.__name__ = f"nan_{field}"
    return fn


# --- 10: FIFOs, devices and huge files are never read -----------------------------------------


def _special_in_store(key: str, make: str) -> Callable[[Path], dict]:
    """``key`` of the store replaced by a FIFO or a link to /dev/zero; verify, quick verify,
    info and a writer must each report it (not block, not read forever, not say 'ok')."""

    def fn(tmp: Path) -> dict:
        store = _store(tmp)
        target = lock_path(store) if key == "LOCK" else store / key
        backup = tmp / "backup"
        if target.exists():
            shutil.copy2(target, backup)
            target.unlink()
        if make == "fifo":
            os.mkfifo(target)
        else:
            target.symlink_to("/dev/zero")
        full = check_store(store)
        quick = check_store(store, deep=False)
        with contextlib.suppress(StoreError):
            store_summary(store)
        try:
            DemoWriter.open(store, durable=False).close()
            wrote = key != "LOCK"  # a writer must refuse special files inside the store
        except StoreError:
            wrote = False
        named = key in " ".join(full.errors + full.warnings)
        if key == "LOCK":
            silent = not any("lock file" in w for w in full.warnings) or wrote
        elif key == "data/t/9":  # beyond the committed rows: readers may ignore it, not a writer
            silent = not named or wrote
        else:
            silent = full.ok or quick.ok or not named or wrote
        target.unlink()
        if backup.exists():
            shutil.copy2(backup, target)
        said = (full.errors or full.warnings or ["nothing"])[0]
        return _result(f"reported: {_one_line(said)}", lost=_lost(store), silent=silent)

    fn.__name__ = f"{make}_as_{key}"
    return fn


def _hostile_file(tmp: Path, make: str, name: str = "cfg.toml") -> Path:
    p = tmp / name
    if make == "fifo":
        os.mkfifo(p)
    elif make == "zero":
        p.symlink_to("/dev/zero")
    elif make == "folder":
        p.mkdir()
    elif make == "huge":
        with open(p, "wb") as f:
            f.truncate(64 << 20)  # sparse: 64 MB of zeros on no disk
    return p


def _sim2d_loader(loader: str, make: str) -> Callable[[Path], dict]:
    def fn(tmp: Path) -> dict:
        from sim2d import load_camera_profile
        from sim2d.distribution import load_distribution
        from sim2d.profile import ProfileError, load_profile

        load = {"profile": load_profile, "camera": load_camera_profile,
                "distribution": load_distribution}[loader]  # fmt: skip
        p = _hostile_file(tmp, make)
        try:
            load(p)
        except ProfileError as e:
            clear = str(p) in str(e) and ("regular file" in str(e) or "more than" in str(e))
            return _result(f"refused: {_one_line(e)}", silent=not clear)
        return _result(f"loaded {make} as a {loader}", silent=True)

    fn.__name__ = f"{make}_as_sim2d_{loader}"
    return fn


def _cli(main: Callable[[list[str]], int], argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = int(e.code or 0)
    return rc, err.getvalue()


def _last_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def _collect_instrument(make: str) -> Callable[[Path], dict]:
    def fn(tmp: Path) -> dict:
        p = _hostile_file(tmp, make)
        out = tmp / "s"
        rc, err = _cli(collect_main, ["sim", "--out", str(out), "--instrument", str(p), "--reps",
                                      "1", "--pegs", "0", "--no-progress", "-q"])  # fmt: skip
        made = (out / ".zgroup").exists() and len(DemoReader(out)) > 0
        return _result(f"exit {rc}: {_one_line(_last_line(err))}", silent=rc == 0 or made)

    fn.__name__ = f"{make}_as_collect_instrument"
    return fn


def _eval_arg(flag: str, make: str) -> Callable[[Path], dict]:
    def fn(tmp: Path) -> dict:
        from deploy.cli import main as deploy_main

        p = _hostile_file(tmp, make, "model.onnx" if flag == "--model" else "cfg.toml")
        argv = ["eval", "--policy", "ivs", "--model", "MODEL", "--trials", "1", "--workers", "1",
                "--no-progress", "--perception", "truth"]  # fmt: skip
        if flag == "--model":
            argv[argv.index("MODEL")] = str(p)
        else:
            model = tmp / "m.onnx"
            model.write_bytes(b"\0")
            argv[argv.index("MODEL")] = str(model)
            argv += [flag, str(p)]
        rc, err = _cli(deploy_main, argv)
        line = _last_line(err)
        kind = {"fifo": "FIFO", "zero": "device", "folder": "directory", "huge": "bytes"}[make]
        says = make == "huge" or kind in line or (flag != "--model" and str(p) in line)
        return _result(f"exit {rc}: {_one_line(line)}", silent=rc == 0 or not says)

    fn.__name__ = f"{make}_as_eval_{flag.strip('-')}"
    return fn


# --- 11: half-trained models ------------------------------------------------------------------


def _fit(tmp: Path, subtasks=("pick", "place"), **kw) -> Path:
    from deploy.policy.preprocess import PreprocessConfig
    from train.fit import FitConfig, fit
    from train.model import ModelConfig
    from train.tiny_store import write_tiny_store

    store = write_tiny_store(tmp / "store", episodes=kw.pop("episodes", 8), seed=3,
                             subtasks=subtasks)  # fmt: skip
    cfg = FitConfig(
        data=str(store), out=str(tmp / "run"), preprocess=PreprocessConfig(crop_size=32,
        radius_px=12.0), model=ModelConfig(members=2, crop_size=32, channels=(4, 8),
        first_stride=1, hidden=16), epochs=kw.pop("epochs", 1), batch_size=8,
        max_steps_per_epoch=2, progress=False, threads=1, **kw,
    )  # fmt: skip
    fit(cfg)
    return tmp / "run"


def _export_cli(run: Path, out: Path, *extra: str) -> tuple[int, str]:
    from train.cli import main as train_main

    return _cli(train_main, ["export", "--run", str(run), "--out", str(out),
                             "--reference-frames", "0", *extra])  # fmt: skip


def _refused_export(**fit_kw) -> Callable[[Path], dict]:
    def fn(tmp: Path) -> dict:
        run = _fit(tmp, **fit_kw)
        out = tmp / "m.onnx"
        rc, err = _export_cli(run, out)
        line = _last_line(err)
        return _result(f"exit {rc}: {_one_line(line)}", silent=rc == 0 or out.exists())

    return fn


def killed_trainer_then_export(tmp: Path) -> dict:
    """SIGKILL after the first of four epochs' checkpoints; export must refuse."""
    import signal
    import time

    root = Path(__file__).resolve().parents[2]
    script = (
        "import sys; sys.path.insert(0, sys.argv[2]); sys.path.insert(0, sys.argv[2] + '/scripts')\n"
        "from pathlib import Path\nimport time\n"
        "import safety_cases.store as s\nimport train.fit as f\n"
        "real = f.save_checkpoint\n"
        "def slow(*a, **k):\n    real(*a, **k); print('ckpt', flush=True); time.sleep(30)\n"
        "f.save_checkpoint = slow\ns._fit(Path(sys.argv[1]), epochs=4)\n"
    )
    p = subprocess.Popen([sys.executable, "-c", script, str(tmp), str(root)],
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and p.stdout.readline().strip() != "ckpt":
            pass
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    finally:
        p.kill()
    out = tmp / "m.onnx"
    rc, err = _export_cli(tmp / "run", out)
    return _result(f"exit {rc}: {_one_line(_last_line(err))}", silent=rc == 0 or out.exists())


def untrained_head_is_refused_by_deploy(tmp: Path) -> dict:
    from deploy.policy.onnx_policy import OnnxEnsemble
    from deploy.trials.eval import refuse_untrained_heads

    run = _fit(tmp, subtasks=("pick",))
    out = tmp / "m.onnx"
    rc, err = _export_cli(run, out, "--allow-partial")
    if rc != 0:
        return _result(f"--allow-partial did not export: {_one_line(_last_line(err))}",
                       silent=True)  # fmt: skip
    pol = OnnxEnsemble(out)
    crop = np.zeros((*pol.input_size, 3), np.uint8)
    held = pol.query(crop, "place")
    try:
        refuse_untrained_heads(pol)
    except ValueError as e:
        refused = f"refused: {_one_line(e)}"
    else:
        return _result("eval accepted a model with an untrained head", silent=True)
    silent = pol.untrained_heads != {"place"} or held.valid or held.terminate
    return _result(refused, silent=silent)


def allow_partial_is_recorded(tmp: Path) -> dict:
    import onnx

    run = _fit(tmp, epochs=3, stop_after=1)
    out = tmp / "m.onnx"
    rc, err = _export_cli(run, out, "--allow-partial", "--no-uncertainty")
    if rc != 0:
        return _result(f"exit {rc}: {_one_line(_last_line(err))}", silent=True)
    md = json.loads({p.key: p.value for p in onnx.load(str(out)).metadata_props}["ivs"])
    partial = md.get("train", {}).get("partial") or []
    return _result(f"exported, recorded: {_one_line(partial[0] if partial else 'nothing')}",
                   silent=not partial)  # fmt: skip


def finished_run_exports(tmp: Path) -> dict:
    run = _fit(tmp)
    out = tmp / "m.onnx"
    rc, err = _export_cli(run, out)
    ok = rc == 0 and out.exists()
    return _result("ok: exported" if ok else f"exit {rc}: {_one_line(_last_line(err))}",
                   silent=not ok)  # fmt: skip


def fifo_as_split_json(tmp: Path) -> dict:
    run = _fit(tmp)
    (run / "split.json").unlink()
    os.mkfifo(run / "split.json")
    out = tmp / "m.onnx"
    rc, err = _export_cli(run, out)
    line = _last_line(err)
    return _result(f"exit {rc}: {_one_line(line)}", silent=rc == 0 or "FIFO" not in line)


# --- the table ----------------------------------------------------------------------------------

_SPELLINGS = [("symlink", _link), ("symlink_chain", _link_chain), ("linked_parent", _linked_parent),
              ("dotdot", _dotdot), ("relative", _relative), ("dot_segments", _dot_segments)]  # fmt: skip
_STORE_KEYS = ["data/rgb/1.0.0.0", "data/encoder_xy/0.0", "meta/episode_ends/0", "meta/subtask/0",
               "data/rgb/.zarray", "meta/peg/.zarray", ".zattrs", ".zgroup", "data/t/9", "LOCK"]  # fmt: skip

CASES: list = [
    *[(9, f"two_writers_{n}", _case(_two_writers(s))) for n, s in _SPELLINGS],
    (9, "two_processes_through_a_symlink", _case(two_processes_through_a_symlink)),
    (9, "lock_file_is_a_symlink", _case(lock_file_is_a_symlink)),
    (9, "lock_file_deleted_under_a_writer", _case(lock_file_deleted_under_a_writer)),
    (9, "crashed_writer_is_taken_over", _case(crashed_writer_is_taken_over)),
    (9, "read_only_store", _case(read_only_store)),
    (9, "full_disk_during_a_commit", _case(full_disk_during_a_commit)),
    (9, "nan_encoder_xy", _case(_nan_pose("encoder_xy", [float("nan"), 0.0]))),
    (9, "inf_roll", _case(_nan_pose("roll", float("inf")))),
    (9, "nan_t", _case(_nan_pose("t", float("nan")))),
    *[
        (10, f"{m}_as_{k}", _case(_special_in_store(k, m)))
        for k in _STORE_KEYS
        for m in ("fifo", "zero")
    ],  # fmt: skip
    *[
        (10, f"{m}_as_sim2d_{ld}", _case(_sim2d_loader(ld, m)))
        for ld in ("profile", "camera", "distribution")
        for m in ("fifo", "zero", "huge", "folder")
    ],  # fmt: skip
    *[(10, f"{m}_as_collect_instrument", _case(_collect_instrument(m))) for m in ("fifo", "zero")],
    *[
        (10, f"{m}_as_eval_model", _case(_eval_arg("--model", m)))
        for m in ("fifo", "zero", "folder", "huge")
    ],  # fmt: skip
    *[
        (10, f"{m}_as_eval_instrument", _case(_eval_arg("--instrument", m)))
        for m in ("fifo", "zero")
    ],
    (10, "fifo_as_split_json", _case(fifo_as_split_json)),
    (11, "export_stopped_run", _case(_refused_export(epochs=3, stop_after=1))),
    (11, "export_picks_only_run", _case(_refused_export(subtasks=("pick",)))),
    (11, "export_without_validation", _case(_refused_export(val_fraction=0.0))),
    (11, "export_one_episode_run", _case(_refused_export(episodes=1))),
    (11, "export_after_sigkill", _case(killed_trainer_then_export)),
    (11, "allow_partial_is_recorded", _case(allow_partial_is_recorded)),
    (11, "untrained_head_is_refused_by_deploy", _case(untrained_head_is_refused_by_deploy)),
    (11, "finished_run_exports", _case(finished_run_exports)),
]
