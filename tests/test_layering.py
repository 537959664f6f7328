"""The import layering of deploy, collect and train, read from the sources (nothing imported).

Every import counts: module level, inside functions, under ``TYPE_CHECKING``. The layers are the
ones drawn in docs/CONTRACTS.md ("Layers") and stated by each sub-package's ``__init__``.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("deploy", "collect", "train", "sim2d")

#: deploy's rooms and their layer: a room imports only rooms on lower layers.
LAYERS = {
    "core": 0,
    "robot": 1,
    "vision": 1,
    "policy": 2,
    "rig": 2,
    "trials": 3,
    "sweeps": 4,
    "daemon": 4,
    "cli": 5,
}
#: what collect and train may take from deploy
LOWER = {"core", "robot", "vision", "policy"}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def sources() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """Our modules that ``name`` imports. ``from X import Y`` counts as importing X.Y when that is
    a module, else X; a module's own ancestor packages (imported implicitly) are left out."""
    out: set[str] = set()
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                pkg = pkg[: len(pkg) - node.level + 1]
                base = ".".join(pkg + ([node.module] if node.module else []))
            for a in node.names:
                sub = f"{base}.{a.name}"
                targets.append(sub if sub in known else base)
        for t in targets:
            while t and t not in known:  # import a.b.c of a module a.b's attribute c
                t = t.rpartition(".")[0]
            if t and t != name and not name.startswith(t + "."):
                out.add(t)
    return out


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    src = sources()
    return {m: imports_of(m, p, set(src)) for m, p in src.items()}


def room(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "deploy" or len(parts) == 1:
        return None
    return parts[1]


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []
    counter = 0
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on.add(start)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
    return found


def test_the_cycle_finder_finds_a_cycle() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_parser_sees_imports_inside_functions_and_type_checking(tmp_path: Path) -> None:
    p = tmp_path / "m.py"
    p.write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from deploy.trials.eval import EvalConfig\n"
        "def f():\n    from deploy.policy import servo\n    import deploy.rig.sim as s\n"
    )
    known = {"deploy.trials.eval", "deploy.policy", "deploy.policy.servo", "deploy.rig.sim"}
    got = imports_of("deploy.core.m", p, known)
    assert got == {"deploy.trials.eval", "deploy.policy.servo", "deploy.rig.sim"}


def test_no_import_circles(graph: dict[str, set[str]]) -> None:
    assert cycles(graph) == []


def test_every_deploy_module_lives_in_a_room() -> None:
    loose = [m for m in sources() if m.startswith("deploy.") and room(m) not in LAYERS]
    assert loose == []
    assert sorted(p.name for p in (ROOT / "deploy").glob("*.py")) == ["__init__.py", "cli.py"]


def test_rooms_import_only_lower_layers(graph: dict[str, set[str]]) -> None:
    bad = []
    for m, deps in graph.items():
        r = room(m)
        for d in deps:
            rd = room(d)
            if r is None or rd is None or rd == r:
                continue
            if LAYERS[rd] >= LAYERS[r]:
                bad.append(f"{m} ({r}, layer {LAYERS[r]}) imports {d} ({rd}, layer {LAYERS[rd]})")
    assert bad == []


def test_the_deploy_package_itself_imports_nothing(graph: dict[str, set[str]]) -> None:
    assert graph["deploy"] == set()


def test_collect_and_train_take_from_the_lower_rooms_only(graph: dict[str, set[str]]) -> None:
    bad = [
        f"{m} imports {d}"
        for m, deps in graph.items()
        if m.split(".")[0] in ("collect", "train")
        for d in deps
        if d.startswith("deploy") and room(d) not in LOWER
    ]
    assert bad == []


def test_package_boundaries(graph: dict[str, set[str]]) -> None:
    """deploy never imports collect or train; collect never train; sim2d none of ours."""
    forbidden = {
        "deploy": ("collect", "train"),
        "collect": ("train",),
        "sim2d": ("deploy", "collect", "train"),
    }
    bad = [
        f"{m} imports {d}"
        for m, deps in graph.items()
        for d in deps
        if d.split(".")[0] in forbidden.get(m.split(".")[0], ())
    ]
    assert bad == []


def declared(text: str) -> set[str]:
    m = re.search(r"^May import: (.+?)\.?$", text, re.M)
    assert m, "no 'May import:' line"
    return set() if m.group(1).startswith("nothing") else {s.strip() for s in m.group(1).split(",")}


@pytest.mark.parametrize("name", [r for r in LAYERS if r != "cli"])
def test_each_room_states_what_it_may_import(name: str, graph: dict[str, set[str]]) -> None:
    """The room's ``__init__`` docstring names rooms below it only, and its modules import no
    room it does not name."""
    doc = ast.get_docstring(ast.parse((ROOT / "deploy" / name / "__init__.py").read_text()))
    assert doc, f"deploy/{name}/__init__.py has no docstring"
    may = declared(doc)
    assert may <= {r for r, n in LAYERS.items() if n < LAYERS[name]}
    used = {room(d) for m, deps in graph.items() if room(m) == name for d in deps}
    assert used - {name, None} <= may, f"deploy.{name} imports {sorted(used - may - {name})}"


def test_contracts_draws_the_same_layers() -> None:
    text = (ROOT / "docs" / "CONTRACTS.md").read_text()
    section = text.split("## Layers", 1)[1].split("\n## ", 1)[0]
    rows = re.findall(r"^\|\s*(\d)\s*\|\s*([a-z, ]+?)\s*\|", section, re.M)
    drawn = {r.strip(): int(n) for n, names in rows for r in names.split(",")}
    assert drawn == LAYERS
