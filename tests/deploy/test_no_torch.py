"""deploy must import on the robot PC, which has no torch (and no train package, and no onnx), and
no zarr: zarr 3 needs Python >= 3.11, and ROS 2 Humble's Python is 3.10 (the demo store is collect's)."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
# onnx (the builder) is a train dependency, onnxruntime is not; zarr and numcodecs are collect's
BLOCKED = ("torch", "train", "onnx", "zarr", "numcodecs", "collect")


def deploy_sources() -> list[Path]:
    """Every module of deploy, in every sub-package (``__init__`` files included)."""
    return sorted((ROOT / "deploy").rglob("*.py"))


def deploy_modules() -> list[str]:
    names = []
    for p in deploy_sources():
        parts = p.relative_to(ROOT).with_suffix("").parts
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return sorted(names)


def test_the_module_list_covers_the_sub_packages() -> None:
    mods = deploy_modules()
    assert {"deploy.daemon.probe", "deploy.policy.servo", "deploy.robot.dvrk"} <= set(mods)
    assert len(mods) > 50


def test_every_deploy_module_imports_without_torch_or_train() -> None:
    code = textwrap.dedent(
        f"""
        import importlib, importlib.abc, json, sys

        BLOCKED = {BLOCKED!r}
        attempts = []

        class Blocker(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    attempts.append(name)
                    raise ImportError(f"{{name}} is blocked: deploy must not need it")
                return None

        for name in BLOCKED:
            for mod in [m for m in sys.modules if m == name or m.startswith(name + ".")]:
                del sys.modules[mod]
        sys.meta_path.insert(0, Blocker())
        failed = {{}}
        for mod in ["deploy"] + {deploy_modules()!r}:
            try:
                importlib.import_module(mod)
            except Exception as e:
                failed[mod] = f"{{type(e).__name__}}: {{e}}"
        loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
        print(json.dumps({{"failed": failed, "attempts": attempts, "loaded": loaded}}))
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["failed"] == {}, report["failed"]
    assert report["attempts"] == [], f"deploy tried to import {report['attempts']}"
    assert report["loaded"] == []


def test_no_torch_or_train_import_anywhere_in_deploy_source() -> None:
    """Also catches imports inside functions, which an import test never executes, and onnx
    (the graph builder; the robot PC has onnxruntime only)."""
    offenders = []
    for path in deploy_sources():
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for name in names:
                if name.split(".")[0] in BLOCKED:
                    offenders.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {name}")
            if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "import_module":
                arg = node.args[0] if node.args else None
                if isinstance(arg, ast.Constant) and str(arg.value).split(".")[0] in BLOCKED:
                    offenders.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {arg.value}")
    assert offenders == []
