"""The command-line convention shared by ``ivs-collect``, ``ivs-train`` and ``ivs-deploy``.

docs/CLI.md states the convention; this module is its one implementation for the three tools
that may import ``deploy`` (``sim2d`` imports none of our packages, so ``sim2d/cli.py`` keeps a
small copy of ``version_string`` and ``run``, and ``tests/test_cli_convention.py`` checks that
all four tools behave alike):

- a human table on stdout; ``--json PATH`` writes the machine result (``-`` = stdout, then the
  table is left out);
- ``--no-progress`` turns progress bars (on stderr) off;
- ``-v`` / ``-q`` set the logging level (INFO by default, ``-v`` DEBUG, ``-q`` WARNING, ``-qq``
  ERROR);
- exit 0 on success, 1 on a runtime error (one line on stderr, no traceback unless ``-v``), 2 on
  a usage error (argparse's message, or ``UsageError``);
- ``--version`` prints the package version and the git revision when there is one;
- every flag has a help text and shows its default; a closed pipe (``| head``) ends quietly.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
from collections.abc import Callable, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

from deploy.core.files import replace_into

EXIT_OK, EXIT_ERROR, EXIT_USAGE = 0, 1, 2
EXIT_INTERRUPTED = 130  # Ctrl-C: 128 + SIGINT, as a shell reports it


class StderrHandler(logging.StreamHandler):
    """Logs to whatever ``sys.stderr`` is at the time of each record (not the stream of the
    moment it was made), so a CLI called in-process by a test does not hold on to a closed
    capture stream."""

    @property  # type: ignore[override]
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, value: Any) -> None:
        pass


class UsageError(Exception):
    """A combination of options that cannot work: exit 2 with the message."""


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Keeps the description's line breaks and appends ``(default: ...)`` to every flag that
    takes a value and is not required (an on/off switch is off by default). A flag whose value
    is None when not given gets no ``(default: None)``: its help says in words what happens
    then (the model's value, the config's, off), which is what the user needs to know."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.required or action.nargs == 0 or action.default is None:
            return action.help
        if isinstance(action.default, float) and action.help and "%(default)" not in action.help:
            return f"{action.help} (default: {action.default:.6g})"  # 1/6 as 0.166667
        return super()._get_help_string(action)


def version_string(prog: str) -> str:
    """``"PROG 0.1.0 (git 1a2b3c4)"``; the revision is left out outside a git checkout."""
    try:
        version = metadata.version("ivs")
    except metadata.PackageNotFoundError:
        version = "unknown"
    rev = git_revision()
    return f"{prog} {version}" + (f" (git {rev})" if rev else "")


def git_revision() -> str | None:
    """The short git revision of the checkout this code runs from (``+dirty`` if changed)."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(
            ["git", "describe", "--always", "--dirty=+dirty", "--abbrev=7"],
            cwd=here, capture_output=True, text=True, timeout=2, check=True,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return rev or None


def parser(prog: str, description: str | None) -> argparse.ArgumentParser:
    """A top-level parser with ``--version``, ``-v`` and ``-q``."""
    p = argparse.ArgumentParser(prog=prog, description=description, formatter_class=HelpFormatter)
    p.add_argument("--version", action="version", version=version_string(prog))
    p.set_defaults(verbose=0, quiet=0)
    add_verbosity(p)
    return p


def add_verbosity(p: argparse.ArgumentParser) -> None:
    """``-v`` / ``-q`` on a (sub)parser; given after the subcommand they still count."""
    p.add_argument(
        "-v", "--verbose", action="count", default=argparse.SUPPRESS,
        help="more logging: -v debug (and tracebacks on errors)",
    )  # fmt: skip
    p.add_argument(
        "-q", "--quiet", action="count", default=argparse.SUPPRESS,
        help="less logging: -q warnings only, -qq errors only",
    )  # fmt: skip


def subparsers(p: argparse.ArgumentParser) -> Any:
    """The subcommand group; its parsers get the shared formatter, ``-v`` / ``-q``, ``--version``
    (also after the subcommand) and remember themselves, so that a `UsageError` prints the
    subcommand's usage line."""
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    add = sub.add_parser
    version = version_string(p.prog)

    def add_parser(name: str, **kw: Any) -> argparse.ArgumentParser:
        kw.setdefault("formatter_class", HelpFormatter)
        if "help" in kw:
            kw.setdefault("description", kw["help"])
        s = add(name, **kw)
        s.add_argument("--version", action="version", version=version)
        add_verbosity(s)
        s.set_defaults(_parser=s)
        return s

    sub.add_parser = add_parser
    return sub


def add_json(p: argparse.ArgumentParser, what: str = "the result") -> None:
    p.add_argument(
        "--json", type=Path, default=None, metavar="PATH",
        help=f"also write {what} as JSON to PATH ('-' = stdout, instead of the table)",
    )  # fmt: skip


def add_termination_overrides(p: Any) -> None:
    """``--omega`` / ``--kappa``: the ensemble's termination rule for this run (eval, replay,
    serve); unset, the model file's own (its metadata)."""
    p.add_argument(
        "--omega", type=float, default=None, help="termination threshold (unset: the model's)"
    )
    p.add_argument(
        "--kappa", type=int, default=None, help="members that must agree (unset: the model's)"
    )


def add_no_progress(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")


def log_level(args: argparse.Namespace) -> int:
    """INFO by default; each -v one level down, each -q one level up."""
    steps = int(getattr(args, "quiet", 0)) - int(getattr(args, "verbose", 0))
    return min(max(logging.INFO + 10 * steps, logging.DEBUG), logging.CRITICAL)


def note(text: str) -> None:
    """A line for the user on stderr (``wrote PATH``), silenced by ``-q`` like INFO logs."""
    if logging.getLogger().isEnabledFor(logging.INFO):
        print(text, file=sys.stderr)


def usage_error(what: Callable[[], Any]) -> Any:
    """``what()``, its ``ValueError`` turned into a `UsageError` (exit 2): for building a
    config from flags, where a value out of range is the user's flag, not a runtime failure."""
    try:
        return what()
    except ValueError as e:
        raise UsageError(one_line(e)) from None


def emit(result: Any, json_path: Path | None, table: Callable[[], str] | str) -> None:
    """Print the human table, and write ``result`` as JSON where ``--json`` asks."""
    if json_path is not None and str(json_path) == "-":
        print(json.dumps(result, indent=2, sort_keys=True, default=str))
        return
    text = table() if callable(table) else table
    if text:
        print(text)
    if json_path is not None:
        write_json(result, json_path)
        note(f"wrote {json_path}")


def check_out_dir(path: str | Path, flag: str, ours: tuple[str, ...] = (), what: str = "") -> None:
    """Refuse, before any work, an output folder that is a file, cannot be made or written, or
    (with ``ours``) already holds files of something else: a folder that exists and is not
    empty must hold at least one of the names in ``ours`` (then it is resumed)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise NotADirectoryError(f"{flag} {p}: is a file, expected a folder")
    if p.is_dir():
        if not os.access(p, os.W_OK):
            raise PermissionError(f"{flag} {p}: cannot write into it")
        if ours and any(p.iterdir()) and not any((p / name).exists() for name in ours):
            raise FileExistsError(
                f"{flag} {p}: holds other files, not {what or 'ours'}; name a new or empty folder"
            )
        return
    check_out(p / "x", flag)  # the first folder that exists on the way must be writable


def check_out(path: str | Path | None, flag: str) -> None:
    """Refuse, before any work, an output path whose folder cannot be made (a file on the way,
    or no write permission); ``-`` and None pass."""
    if path is None or str(path) == "-":
        return
    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(f"{flag} {p}: is a folder, expected a file name")
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise NotADirectoryError(f"{flag} {p}: {parent} is a file, not a folder")
            if not os.access(parent, os.W_OK):
                raise PermissionError(f"{flag} {p}: cannot write into {parent}")
            return


def write_json(result: Any, path: str | Path) -> None:
    """Write JSON atomically (temp file + rename; the folder is created); a device or FIFO
    named as the path (``/dev/null``) is written through, never replaced (`replace_into`)."""
    p = Path(path)
    check_out(p, "--json")
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(json.dumps(result, indent=2, sort_keys=True, default=str) + "\n")
    replace_into(tmp, p)


def human(v: Any) -> str:
    """A value as a person reads it in a table: floats to 4 significant digits, None as "-",
    yes/no, ``{'pick': 21}`` as ``pick 21``, lists comma-separated (JSON keeps full values)."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {human(x)}" for k, x in v.items()) or "-"
    if isinstance(v, (list, tuple)):
        return ", ".join(human(x) for x in v) or "-"
    return str(v)


def table(rows: Sequence[tuple[str, Any]]) -> str:
    """Two aligned columns; the values through `human`."""
    if not rows:
        return ""
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {human(v)}" for k, v in rows)


def run(
    prog: str,
    build: Callable[[], argparse.ArgumentParser],
    argv: Sequence[str] | None,
    dispatch: Callable[[argparse.Namespace], int | None] | None = None,
) -> int:
    """Parse, configure logging, run ``dispatch(args)`` (default ``args.func(args)``) and map
    what happens to the exit code of the convention."""
    ap = build()
    verbose = False
    args: argparse.Namespace | None = None
    try:
        args = ap.parse_args(argv)  # exits 2 on a usage error (0 after --help / --version)
        logging.basicConfig(
            level=log_level(args), format="%(levelname)s %(name)s: %(message)s",
            handlers=[StderrHandler()], force=True,
        )  # fmt: skip
        verbose = int(getattr(args, "verbose", 0)) > 0
        rc = dispatch(args) if dispatch else args.func(args)
        sys.stdout.flush()
        return int(rc or 0)
    except UsageError as e:
        getattr(args, "_parser", ap).print_usage(sys.stderr)
        print(f"{prog}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:
        quiet_broken_pipe()
        return EXIT_OK
    except KeyboardInterrupt:
        again = " (rerun the same command to resume)" if getattr(args, "resumable", False) else ""
        print(f"{prog}: interrupted{again}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as e:  # a runtime error: one line, the traceback only with -v
        if verbose:
            logging.getLogger(prog).exception("traceback")
        print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
        return EXIT_ERROR


def quiet_broken_pipe() -> None:
    """The reader went away (``| head``): point stdout at /dev/null so that the flush at exit
    does not complain again."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())


def one_line(e: BaseException) -> str:
    """An exception as one line that names the problem."""
    text = " ".join(str(e).split()) or type(e).__name__
    if isinstance(e, OSError) and e.filename and str(e.filename) not in text:
        text = f"{text}: {e.filename}"
    return text
