"""What the README and the justfile tell a user stays true: every ``ivs-*`` command in the
README's bash blocks parses with the real parser (and its ``--help`` runs), every ``just``
recipe it names exists, the recipes' paths form one pipeline, and no comment or doc cites a
document outside the repository."""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

import collect.cli
import deploy.cli
import sim2d.cli
import train.cli

ROOT = Path(__file__).resolve().parents[1]
PARSERS = {
    "ivs-sim": sim2d.cli.build_parser,
    "ivs-collect": collect.cli.build_parser,
    "ivs-train": train.cli._parser,
    "ivs-deploy": deploy.cli.build_parser,
}


def _bash_commands(markdown: str) -> list[list[str]]:
    """Commands in ```bash blocks: continuation lines joined, comments dropped."""
    out = []
    for block in re.findall(r"```bash\n(.*?)```", markdown, flags=re.S):
        text = block.replace("\\\n", " ")
        for line in text.splitlines():
            words = shlex.split(line, comments=True)
            if words:
                out.append(words)
    return out


def _readme_commands(tool_prefix: str) -> list[list[str]]:
    cmds = _bash_commands((ROOT / "README.md").read_text())
    return [c for c in cmds if Path(c[0]).name.startswith(tool_prefix)]


README_IVS = _readme_commands("ivs-")


def test_readme_has_commands_of_all_four_tools() -> None:
    assert {Path(c[0]).name for c in README_IVS} == set(PARSERS)


@pytest.mark.parametrize("cmd", README_IVS, ids=lambda c: " ".join(c[:2]))
def test_readme_command_parses_and_its_help_runs(cmd: list[str], capsys) -> None:
    build = PARSERS[Path(cmd[0]).name]
    args = cmd[1:]
    if "..." not in args:
        build().parse_args(args)  # a flag the tool does not have exits 2 and fails here
    sub = [a for a in args[:1] if not a.startswith("-")]
    with pytest.raises(SystemExit) as e:
        build().parse_args([*sub, "--help"])
    assert e.value.code == 0
    assert "usage:" in capsys.readouterr().out


JUST = shutil.which("just") or str(ROOT / ".venv" / "bin" / "just")


def _just(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [JUST, "--justfile", str(ROOT / "justfile"), *args],
        capture_output=True, text=True, check=True, cwd=ROOT,
    )  # fmt: skip


def _dry(recipe: str) -> list[str]:
    """The tool command a recipe runs (``just -n`` prints it, variables filled in, on stderr)."""
    lines = [ln for ln in _just("-n", recipe).stderr.splitlines() if "ivs-" in ln]
    return shlex.split(lines[-1])


def _flag(cmd: list[str], name: str) -> str:
    return cmd[cmd.index(name) + 1]


@pytest.mark.skipif(not Path(JUST).exists(), reason="no just")
def test_justfile_paths_form_one_pipeline() -> None:
    collect_sim, train_, export, eval_ivs, replay = (
        _dry(r) for r in ("collect-sim", "train", "export", "eval-ivs", "replay")
    )
    assert _flag(train_, "--data") == _flag(collect_sim, "--out")
    assert _flag(export, "--run") == _flag(train_, "--out")
    assert _flag(eval_ivs, "--model") == _flag(export, "--out") == _flag(replay, "--model")
    # the validated recipe: demo seed 100, fit seed 4, and the termination rule is the tools'
    # own default (the paper's omega 0.7 / kappa 3), so the README's commands typed as written
    # give it too
    assert _flag(collect_sim, "--seed") == "100" and _flag(train_, "--seed") == "4"
    assert "--omega" not in export and "--kappa" not in export
    from dataclasses import fields

    from train.fit import FitConfig

    defaults = {f.name: f.default for f in fields(FitConfig)}
    assert (defaults["omega"], defaults["kappa"]) == (0.7, 3)
    for cmd in (collect_sim, train_, export, eval_ivs, replay):
        tool = Path(cmd[0]).name
        PARSERS[tool]().parse_args(cmd[1:])
    recipes = set(_just("--summary").stdout.split())
    for words in _bash_commands((ROOT / "README.md").read_text()):
        if Path(words[0]).name == "just":
            assert words[1] in recipes, f"README names `just {words[1]}`, no such recipe"


@pytest.mark.skipif(not Path(JUST).exists(), reason="no just")
def test_readme_names_every_recipe_and_the_flag_first_pitfall_is_caught() -> None:
    readme = (ROOT / "README.md").read_text()
    for recipe in _just("--summary").stdout.split():
        assert f"`{recipe}`" in readme, f"README does not name the recipe `{recipe}`"
    # a flag where a recipe's named parameter goes is refused, not taken as the instrument
    for recipe in ("eval-ivs", "eval-uncal", "view", "replay", "sweep"):
        r = subprocess.run([JUST, "--justfile", str(ROOT / "justfile"), recipe, "--trials", "5"],
                           capture_output=True, text=True, cwd=ROOT)  # fmt: skip
        assert r.returncode != 0 and "before the flags" in r.stderr, (recipe, r.stderr)


def test_every_readme_picture_has_the_command_that_makes_it() -> None:
    """Each picture README shows or links is written by a command README gives (its path, or
    its folder, after --out or --frame), so a reader can make it again."""
    readme = (ROOT / "README.md").read_text()
    pictures = set(re.findall(r"\]\((docs/[^)\s]+\.(?:png|gif))\)", readme))
    assert len(pictures) >= 5, pictures
    written = set()
    for m in re.finditer(r"--(?:out|frame)\s+([^\s`),;]+)", readme):
        written.add(m.group(1).rstrip("/"))
    for pic in sorted(pictures):
        assert (ROOT / pic).is_file(), f"README shows {pic}, which is not in the repository"
        assert pic in written or str(Path(pic).parent) in written, (
            f"README shows {pic} but no command of it writes it (--out / --frame)"
        )


# Files owned elsewhere that still cite documents outside the repository; empty it as they go.
CITATIONS_PENDING: set[str] = set()  # files allowed to cite outside documents: none
# Each word is spelled with a one-letter class so that this line does not match itself.
CITATION = re.compile(r"B[R]IEF|\bissue[ -]\d|the l[e]ad\b|l[e]ad's|share[d]/")


def test_no_citations_of_documents_outside_the_repository() -> None:
    r = subprocess.run(
        ["git", "ls-files", "*.py", "*.md", "justfile", "*.toml"],
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    tracked = r.stdout.split() if r.returncode == 0 else []
    if not tracked:  # not a git checkout (an unpacked sdist): every such file but the venvs'
        tracked = [
            str(f.relative_to(ROOT)) for pattern in ("*.py", "*.md", "justfile", "*.toml")
            for f in ROOT.rglob(pattern)
            if not any(part.startswith(".") for part in f.relative_to(ROOT).parts)
        ]  # fmt: skip
    assert tracked
    bad = []
    for rel in tracked:
        if rel in CITATIONS_PENDING:
            continue
        text = (ROOT / rel).read_text(errors="replace")
        bad += [f"{rel}:{i}" for i, ln in enumerate(text.splitlines(), 1) if CITATION.search(ln)]
    assert not bad, f"cite the fact or docs/ instead: {bad}"


@pytest.mark.parametrize("script", sorted(p.name for p in (ROOT / "scripts").glob("*.py")))
def test_every_script_shows_its_help(script: str) -> None:
    import sys

    p = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / script), "--help"],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    assert p.returncode == 0 and "usage:" in p.stdout, p.stderr[-500:]
