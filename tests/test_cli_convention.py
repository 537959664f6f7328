"""All four tools follow one command-line convention (docs/CLI.md), through their real entry
points: --version, help and a default on every flag, exit 0 / 1 / 2, one-line errors, a quiet
end when the reader of stdout goes away."""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

import collect.cli
import deploy.cli
import sim2d.cli
import train.cli
from deploy.core import conventions as cli_common

TOOLS = {
    "ivs-sim": (sim2d.cli.build_parser, sim2d.cli.main, "sim2d.cli"),
    "ivs-collect": (collect.cli.build_parser, collect.cli.main, "collect.cli"),
    "ivs-train": (train.cli._parser, train.cli.main, "train.cli"),
    "ivs-deploy": (deploy.cli.build_parser, deploy.cli.main, "deploy.cli"),
}
# A runtime error for each tool: the arguments parse, the work cannot be done.
RUNTIME_ERRORS = {
    "ivs-sim": ["snapshot", "--instrument", "no_such_profile"],
    "ivs-collect": ["info", "/nonexistent/store"],
    "ivs-train": ["export", "--run", "/nonexistent/run", "--out", "/tmp/x.onnx"],
    "ivs-deploy": ["eval", "--instrument", "no_such_profile", "--trials", "1", "-q"],
}


# The daemon's own flags of `ivs-deploy serve` that do not yet follow the convention.
SERVE_PENDING: set[str] = set()


def _exit_code(main, argv: list[str]) -> int:
    with pytest.raises(SystemExit) as e:
        main(argv)
    return e.value.code


def _parsers(p: argparse.ArgumentParser, name: str):
    yield name, p
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                yield from _parsers(sub, f"{name} {sub_name}")


@pytest.mark.parametrize("tool", TOOLS)
def test_version_names_the_package(tool: str, capsys) -> None:
    assert _exit_code(TOOLS[tool][1], ["--version"]) == 0
    out = capsys.readouterr().out.strip()
    from importlib import metadata

    rev = subprocess.run(
        ["git", "describe", "--always", "--dirty=+dirty", "--abbrev=7"],
        cwd=Path(__file__).parent, capture_output=True, text=True,
    )  # fmt: skip
    want = f"{tool} {metadata.version('ivs')}"  # what the package says, not what printed it
    if rev.returncode == 0 and rev.stdout.strip():
        want += f" (git {rev.stdout.strip()})"
    assert out == want, (out, want)


@pytest.mark.parametrize("tool", TOOLS)
def test_every_flag_has_help_and_shows_its_default(tool: str) -> None:
    build, _, _ = TOOLS[tool]
    for name, p in _parsers(build(), tool):
        assert issubclass(p.formatter_class, argparse.ArgumentDefaultsHelpFormatter), name
        flags = {a.dest for a in p._actions}
        assert {"verbose", "quiet"} <= flags, f"{name}: no -v / -q"
        for a in p._actions:
            if isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            if name == "ivs-deploy serve" and a.dest in SERVE_PENDING:
                continue  # docs/CLI.md, "Not yet converted"
            assert a.help and a.help != argparse.SUPPRESS, f"{name} {a.option_strings}: no help"
            if a.option_strings and a.option_strings[0] == "--json":
                assert a.metavar == "PATH" and "'-' = stdout" in a.help, name
            if a.option_strings and a.option_strings[0] in ("--quiet", "--no-progress"):
                assert a.option_strings[0] != "--quiet" or a.dest == "quiet", name


@pytest.mark.parametrize("tool", TOOLS)
def test_usage_error_exits_2(tool: str, capsys) -> None:
    assert _exit_code(TOOLS[tool][1], ["no-such-command"]) == 2
    assert "invalid choice" in capsys.readouterr().err


@pytest.mark.parametrize("tool", TOOLS)
def test_runtime_error_is_one_line_and_exit_1(tool: str, capsys) -> None:
    _, main, _ = TOOLS[tool]
    assert main(RUNTIME_ERRORS[tool]) == 1
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith(f"{tool}: error: "), err
    assert "Traceback" not in err[0]


def test_bad_out_and_taken_port_are_one_line(tmp_path: Path, assets_dir: Path, capsys) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert deploy.cli.main(["eval", "-q", "--trials", "1", "--no-progress", "--workers", "1",
                            "--json", str(blocker / "out.json")]) == 1  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a file, not a folder" in err[0], err
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = str(taken.getsockname()[1])
        model = str(next(assets_dir.glob("*.onnx")))
        assert deploy.cli.main(["serve", "-q", "--model", model, "--port", port]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ivs-deploy: error: ") and "in use" in err[0], err


@pytest.mark.parametrize("tool", TOOLS)
def test_closed_pipe_ends_quietly(tool: str) -> None:
    module = TOOLS[tool][2]
    r, w = os.pipe()
    os.close(r)  # nobody reads: every write to stdout raises BrokenPipeError
    try:
        p = subprocess.run(
            [sys.executable, "-m", module, "--help"], stdout=w, stderr=subprocess.PIPE,
            text=True, timeout=60,
        )  # fmt: skip
    finally:
        os.close(w)
    assert p.returncode == 0 and "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr


def test_log_levels() -> None:
    ns = argparse.Namespace
    assert cli_common.log_level(ns(verbose=0, quiet=0)) == 20
    assert cli_common.log_level(ns(verbose=1, quiet=0)) == 10
    assert cli_common.log_level(ns(verbose=0, quiet=1)) == 30
    assert cli_common.log_level(ns(verbose=0, quiet=2)) == 40


@pytest.mark.parametrize("tool", TOOLS)
def test_version_after_any_subcommand(tool: str, capsys) -> None:
    build, main, _ = TOOLS[tool]
    want = cli_common.version_string(tool).split(" ", 1)[1]
    for name, _p in list(_parsers(build(), tool))[1:]:
        argv = name.split()[1:] + ["--version"]
        assert _exit_code(main, argv) == 0, name
        assert capsys.readouterr().out.strip() == f"{tool} {want}", name


# Values out of their range: usage errors (exit 2, the subcommand's usage line), before any work.
OUT_OF_RANGE = [
    ("ivs-collect", ["sim", "--out", "{tmp}/store", "--reps", "0"], "reps"),
    ("ivs-collect", ["sim", "--out", "{tmp}/store", "--pegs", "12"], "pegs"),
    ("ivs-collect", ["sim", "--out", "{tmp}/store", "--subtasks", "pik"], "subtasks"),
    ("ivs-train", ["fit", "--data", "{tmp}/none", "--out", "{tmp}/run", "--epochs", "0"], "epochs"),
    ("ivs-train", ["fit", "--data", "{tmp}/none", "--out", "{tmp}/run", "--ensemble", "0"],
     "members"),
    ("ivs-sim", ["sample-profiles", "lnd_1to2x", "--n", "0", "--out", "{tmp}/draws"], "--n"),
    ("ivs-deploy", ["eval", "--trials", "0"], "--trials"),
]  # fmt: skip


@pytest.mark.parametrize(("tool", "argv", "word"), OUT_OF_RANGE)
def test_a_value_out_of_range_is_a_usage_error_before_any_work(
    tool: str, argv: list[str], word: str, tmp_path: Path, capsys
) -> None:
    _, main, _ = TOOLS[tool]
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own error() exits
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2, err
    assert f"usage: {tool} {argv[0]}" in err, err  # the subcommand's usage, not the tool's
    assert word in err.splitlines()[-1] and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # nothing was made


def test_quiet_hides_the_wrote_lines(tmp_path: Path, capsys) -> None:
    out = tmp_path / "e.json"
    argv = ["eval", "--policy", "uncal", "--trials", "1", "--no-progress", "--json", str(out)]
    assert deploy.cli.main(argv) == 0
    assert f"wrote {out}" in capsys.readouterr().err
    assert deploy.cli.main([*argv, "-q"]) == 0
    assert "wrote" not in capsys.readouterr().err and out.exists()


def test_serve_takes_its_log_level_from_v_and_q() -> None:
    from deploy.daemon.args import _log_options

    p = deploy.cli.build_parser()

    def level(*flags: str) -> str:
        return _log_options(p.parse_args(["serve", "--model", "m.onnx", *flags]))["log_level"]

    assert level() == "INFO" and level("-v") == "DEBUG" and level("-q") == "WARNING"
    assert level("-qqq") == "ERROR" and level("-q", "--log-level", "DEBUG") == "DEBUG"


def test_fits_flag_defaults_are_the_configs_defaults() -> None:
    """What `fit --help` shows is what a run with no flags uses: the FitConfig built from the
    bare command equals the dataclasses' own defaults, field by field."""
    from dataclasses import asdict

    from deploy.policy.preprocess import PreprocessConfig
    from train.fit import FitConfig
    from train.model import ModelConfig

    a = train.cli._parser().parse_args(["fit", "--data", "d", "--out", "o"])
    built = asdict(train.cli.build_fit_config(a))
    plain = asdict(FitConfig(data="d", out="o", model=ModelConfig(), preprocess=PreprocessConfig()))
    assert built == plain


def test_no_flag_shows_a_default_of_none() -> None:
    """A flag that is None when not given says in words what happens then; its help never shows
    '(default: None)' (help texts read through the formatter, as --help prints them)."""
    for tool, (build, _, _) in TOOLS.items():
        for name, p in _parsers(build(), tool):
            text = p.format_help()
            assert "(default: None)" not in text, f"{name}: {text}"
            assert "0.16666666" not in text and "0.83333333" not in text, name  # floats as %g


# Outputs refused before any work: a folder where a file goes, a file where a folder goes, a
# folder of something else. "{dir}" is an existing folder, "{file}" an existing file.
BAD_OUTPUTS = [
    ("ivs-train", ["export", "--run", "{run}", "--out", "{dir}"], "--out"),
    ("ivs-train", ["calibrate", "--data", "{file}", "--out", "{dir}"], "--out"),
    ("ivs-collect", ["fiducial", "--out", "{dir}", "--samples", "10"], "--out"),
    ("ivs-train", ["fit", "--data", "{dir}", "--out", "{file}"], "--out"),
    ("ivs-train", ["fit", "--data", "{dir}", "--out", "{other}"], "--out"),
    ("ivs-train", ["fit", "--data", "{tmp}/no_store", "--out", "{tmp}/run"], "--data"),
    ("ivs-sim", ["sample-profiles", "lnd_1to2x", "--out", "{file}"], "--out"),
    ("ivs-sim", ["snapshot", "--out", "{dir}"], "--out"),
    ("ivs-deploy", ["plot", "{file}", "--out", "{dir}"], "--out"),
    ("ivs-deploy", ["sweep", "{file}", "--out", "{other}"], "--out"),
    ("ivs-deploy", ["eval", "--trials", "1", "--json", "{dir}"], "--json"),
    ("ivs-deploy", ["eval", "--trials", "1", "--plot", "{dir}"], "--plot"),
]


@pytest.mark.parametrize(("tool", "argv", "flag"), BAD_OUTPUTS)
def test_bad_outputs_are_refused_before_any_work(
    tool: str, argv: list[str], flag: str, tmp_path: Path, monkeypatch, capsys
) -> None:
    import collect.fiducial
    import train.calibration
    import train.export
    import train.fit

    def must_not_run(*a, **k):
        raise AssertionError("the work started before the output was checked")

    for mod, name in [(train.export, "export"), (train.calibration, "fit_calibration"),
                      (collect.fiducial, "record"), (train.fit, "fit"),
                      (deploy.cli, "evaluate")]:  # fmt: skip
        monkeypatch.setattr(mod, name, must_not_run)
    (tmp_path / "dir").mkdir()
    (tmp_path / "file").write_text("x\n")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("someone else's\n")
    subs = {"{dir}": "dir", "{file}": "file", "{other}": "other", "{run}": "dir"}
    argv = [str(tmp_path / subs[a]) if a in subs else a.replace("{tmp}", str(tmp_path))
            for a in argv]  # fmt: skip
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert TOOLS[tool][1](argv) == 1
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith(f"{tool}: error: {flag} "), err
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_tables_print_values_for_people() -> None:
    text = cli_common.table(
        [("frames", {"pick": 21, "place": 0}), ("wall_s", 0.41209637599990856),
         ("precision", None), ("complete", True), ("pegs", [3, 6]), ("episodes", 4)]
    )  # fmt: skip
    assert text.splitlines() == [
        "frames     pick 21, place 0", "wall_s     0.4121", "precision  -",
        "complete   yes", "pegs       3, 6", "episodes   4",
    ]  # fmt: skip


def test_an_ivs_trial_logs_no_line_per_correction_at_info(assets_dir: Path) -> None:
    """Per-correction and per-episode lines are DEBUG: INFO is a handful of lines per command."""
    argv = ["eval", "--policy", "ivs", "--model", str(assets_dir / "regress_A_k4.onnx"),
            "--trials", "1", "--workers", "1", "--no-progress", "--json", "-"]  # fmt: skip
    run = lambda *extra: subprocess.run(  # noqa: E731
        [sys.executable, "-m", "deploy.cli", *argv, *extra], capture_output=True, text=True,
        timeout=300,
    ).stderr.splitlines()  # fmt: skip
    info = [ln for ln in run() if ln.startswith("INFO ")]
    assert any("loaded" in ln for ln in info) and len(info) <= 4, info
    debug = [ln for ln in run("-v") if ln.startswith("DEBUG deploy.policy.servo: correction")]
    assert len(debug) >= 24, len(debug)  # the lines are there at -v: start and end of each
