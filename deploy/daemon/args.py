"""``ivs-deploy serve``: the flags, the configs built from them, and the command.

The only place that knows about flags: it builds a ``ServeConfig`` and a
``deploy.daemon.session.SessionConfig`` and calls ``serve``. Exit codes: 0 clean stop (SIGTERM/SIGINT),
1 runtime error (port taken, model refused, backend failed; one line on stderr, no traceback),
2 usage error (argparse, or options that contradict each other).
"""

from __future__ import annotations

import argparse
import logging
import os
import stat
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from deploy.core import conventions as cc
from deploy.core.files import read_regular_text
from deploy.daemon.config import TOKEN_ENV, DaemonConfigError, ServeConfig, check_bind
from deploy.daemon.logs import configure_logging
from deploy.daemon.server import Session, serve
from deploy.daemon.session import SessionConfig, build_session, default_on_uncertain
from deploy.rig.hardware import add_hardware_args, hardware_config_from_args

log = logging.getLogger(__name__)

#: ``SessionConfig -> session``: builds the loaded, connected session.
SessionFactory = Callable[[SessionConfig], Session]
PROG = "ivs-deploy"
TOKEN_MAX_BYTES = 4096  # far above any bearer token


def add_serve_args(
    parser: Any,
    session_factory: SessionFactory | None = None,
) -> argparse.ArgumentParser:
    """Add ``ivs-deploy serve`` to a CLI.

    ``parser`` is either the CLI's subparsers action (a ``serve`` subcommand is created) or an
    ``ArgumentParser`` (the options are added to it). ``args.func`` is set to ``cmd_serve``,
    which builds the session with ``session_factory(SessionConfig)`` (default:
    ``deploy.daemon.session.build_session``) and runs ``serve``.
    """
    if isinstance(parser, argparse._SubParsersAction):
        parser = parser.add_parser(
            "serve",
            help="run the robot-PC daemon (HTTP/JSON control API on 127.0.0.1)",
            description="Bind the control API, load the model once, connect the backend, serve.",
            formatter_class=cc.HelpFormatter,
        )
    else:
        parser.formatter_class = cc.HelpFormatter
    m = parser.add_argument_group("model")
    m.add_argument("--model", required=True, help="the exported ONNX ensemble")
    m.add_argument(
        "--ensemble-size", type=int, default=None, help="use the first K members (None: all)"
    )
    m.add_argument("--threads", type=int, default=1, help="onnxruntime threads")
    cc.add_termination_overrides(m)
    m.add_argument(
        "--reapproach", type=float, default=None, metavar="MM",
        help="re-approach gate of pick corrections (docs/DEPLOY.md, 'Re-approach'; 0: off). "
        "None: on at the servo's default in sim, off on the dVRK until you turn it on",
    )  # fmt: skip
    m.add_argument(
        "--on-uncertain", choices=["hold", "report", "ignore"], default=None,
        help="what a query the model's safety signal flags uncertain does (docs/DEPLOY.md): "
        f"hold stops the correction, report only counts it. None: "
        f"{default_on_uncertain('dvrk')} on the dVRK, {default_on_uncertain('sim')} in sim",
    )  # fmt: skip
    b = parser.add_argument_group("backend")
    b.add_argument(
        "--backend", choices=["sim", "dvrk", "sim-dvrk"], default="sim",
        help="robot + camera: sim2d, the dVRK, or sim-dvrk: a rehearsal of the dVRK path (adapter,"
        " crtk, RGB-D, registration) on a fake arm wired to the simulator",
    )  # fmt: skip
    b.add_argument("--instrument", default="A", help="sim: profile name or TOML path")
    b.add_argument("--sim-seed", type=int, default=0, help="sim: seed of the first scene")
    add_hardware_args(parser)
    g = parser.add_argument_group("daemon")
    g.add_argument("--host", default="127.0.0.1", help="bind address (off loopback: a token)")
    g.add_argument("--port", type=int, default=8765, help="TCP port")
    g.add_argument(
        "--token-file",
        default=None,
        help=f"file holding the bearer token (else ${TOKEN_ENV}); required off loopback",
    )
    g.add_argument(
        "--log-file", default=None,
        help="append JSON-lines logs here (else stderr); it rotates at --log-max-mb",
    )  # fmt: skip
    g.add_argument(
        "--log-max-mb", type=float, default=ServeConfig.log_max_bytes / 2**20,
        help="rotate the log file at this size (MiB)",
    )  # fmt: skip
    g.add_argument(
        "--log-backups", type=int, default=ServeConfig.log_backups,
        help="rotated log files kept (FILE.1 is the newest)",
    )  # fmt: skip
    g.add_argument(
        "--state-dir", default=None,
        help="folder of the job journal (docs/DEPLOY.md, 'Journal'). "
        "None: the --log-file's folder; no journal without either",
    )  # fmt: skip
    g.add_argument(
        "--log-level",
        default=None,
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="log threshold (None: INFO, one level down per -v, up per -q, as every tool)",
    )
    g.add_argument("--plain-logs", action="store_true", help="human-readable logs, not JSON")
    parser.set_defaults(func=cmd_serve, session_factory=session_factory)
    return parser


def read_token(token_file: str | None) -> str | None:
    """The bearer token from ``token_file`` (else ``$IVS_DEPLOY_TOKEN``); a file others can
    read is used but logged as a warning."""
    if token_file:
        path = Path(token_file)
        try:  # a regular file only (a FIFO named here must not block the start), at most 4 KiB
            token = read_regular_text(path, TOKEN_MAX_BYTES, "token file").strip()
            mode = path.stat().st_mode
        except OSError as e:  # read_regular's messages start with the path
            raise DaemonConfigError(e.strerror or f"token file {token_file}: {e}") from e
        except ValueError as e:  # not UTF-8
            raise DaemonConfigError(str(e)) from e
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            log.warning(
                "token file is readable by group/others: chmod 600 it",
                extra={"fields": {"path": token_file, "mode": oct(stat.S_IMODE(mode))}},
            )
        if not token:
            raise DaemonConfigError(f"token file {token_file} is empty")
        return token
    return os.environ.get(TOKEN_ENV) or None


def serve_config_from_args(args: argparse.Namespace) -> ServeConfig:
    """The ``ServeConfig`` for options added by ``add_serve_args``."""
    return ServeConfig(
        host=args.host,
        port=args.port,
        token=read_token(args.token_file),
        state_dir=args.state_dir,
        **_log_options(args),
    )


def _level_of_verbosity(args: argparse.Namespace) -> str:
    """-v / -q as every tool reads them, clamped to the daemon's DEBUG..ERROR."""
    level = min(max(cc.log_level(args), logging.DEBUG), logging.ERROR)
    return logging.getLevelName(level)


def _log_options(args: argparse.Namespace) -> dict[str, Any]:
    mb = args.log_max_mb
    if not (isinstance(mb, float) and 0 < mb < 1e6):
        raise DaemonConfigError(f"--log-max-mb must be a positive size in MiB, got {mb!r}")
    return {
        "log_file": args.log_file,
        "log_level": args.log_level or _level_of_verbosity(args),
        "log_json": not args.plain_logs,
        "log_max_bytes": int(mb * 2**20),
        "log_backups": args.log_backups,
    }


def session_config_from_args(args: argparse.Namespace) -> SessionConfig:
    """The ``SessionConfig`` for options added by ``add_serve_args``."""
    hardware = hardware_config_from_args(args) if args.backend == "dvrk" else None
    return SessionConfig(
        model=args.model,
        ensemble_size=args.ensemble_size,
        threads=args.threads,
        omega=args.omega,
        kappa=args.kappa,
        backend=args.backend,
        instrument=args.instrument,
        sim_seed=args.sim_seed,
        hardware=hardware,
        reapproach_mm=args.reapproach,
        on_uncertain=args.on_uncertain,
    )


def _fail(message: str, code: int) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return code


def cmd_serve(args: argparse.Namespace) -> int:
    """``ivs-deploy serve``: check the options, bind the port (a taken port fails here, before
    the model loads), build the session while /health answers, serve until SIGTERM."""
    try:
        session_cfg = session_config_from_args(args)
        log_cfg = ServeConfig(host=args.host, port=args.port, **_log_options(args))
        configure_logging(log_cfg)
        cfg = serve_config_from_args(args)  # reads the token (and warns about its mode)
        check_bind(cfg)
    except (ValueError, OSError) as e:  # DaemonConfigError is a ValueError
        return _fail(str(e), 2)
    factory: SessionFactory = getattr(args, "session_factory", None) or build_session
    try:
        return serve(cfg, build=lambda: factory(session_cfg), install_logging=False)
    except Exception as e:  # the port, the model or the backend refused; the message says which
        return _fail(str(e) or type(e).__name__, 1)
