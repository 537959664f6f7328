"""The robot-PC daemon: a small local HTTP/JSON control API around a loaded IVS session.

Endpoints (all answers are JSON; errors are ``{"error": message}`` with a 4xx/5xx status):

    GET  /health            liveness: {"ok": true, "ready": bool, "busy": bool, "uptime_s": s}
    GET  /status            daemon state (current and last job) + session.status()
    GET  /metrics           request/job/connection counters + session.metrics()
    GET  /jobs, /jobs/<id>  recent motion jobs and their results
    POST /trial   {"seed": int, "wait": bool?}                      run one trial
    POST /subtask {"kind": "pick"|"place", "peg": int?, "block": int?, "wait": bool?}
    POST /abort   {}        stop the running job within one control tick (robot holds)

Motion requests are serialised: one job at a time, in a worker thread, so ``/abort`` is answered
at once; a second motion request while one runs gets 409. POSTs return 202 with the job record,
or 200 with the finished job when ``"wait": true``.

Modules, one job each: ``config`` (``ServeConfig``, the bind rule), ``validate`` (request
parsing: every failure a 4xx), ``jobs`` (the job slot and its abort), ``http`` (the server and
handler: backlog, connection cap, request deadline, 405 with Allow), ``server`` (``Daemon``,
``serve``: bind first, build the session while /health answers), ``logs`` (JSON lines),
``args`` (the ``serve`` flags and ``cmd_serve``), ``session`` (``RobotSession``: the sim or the
dVRK behind the endpoints, built by ``build_session``). The rules and limits: docs/DEPLOY.md.

The session (``deploy.daemon.session.RobotSession``, or a fake in tests) must provide::

    run_trial(*, seed: int, abort: threading.Event) -> dict
    run_subtask(*, kind: str, peg: int | None, block: int | None, abort: threading.Event) -> dict
    abort() -> None        # called on /abort and at shutdown, besides setting the job's event
    status() -> dict
    metrics() -> dict
    close() -> None        # optional; called once at shutdown; must leave the robot holding
    check_subtask(*, kind, peg, block) -> None   # optional; raise ValueError to refuse (409,
                                                 # or the exception's ``status``)

May import: core, robot, vision, policy, rig, trials.
"""

from deploy.daemon.args import (
    SessionFactory,
    add_serve_args,
    cmd_serve,
    read_token,
    serve_config_from_args,
    session_config_from_args,
)
from deploy.daemon.config import TOKEN_ENV, DaemonConfigError, ServeConfig, check_bind, is_loopback
from deploy.daemon.jobs import Job, JobRunner
from deploy.daemon.logs import JsonFormatter, configure_logging
from deploy.daemon.server import BindError, Daemon, Session, serve
from deploy.daemon.validate import KIT_BLOCKS, KIT_PEGS, RequestError, parse_body

__all__ = [
    "KIT_BLOCKS",
    "KIT_PEGS",
    "TOKEN_ENV",
    "BindError",
    "Daemon",
    "DaemonConfigError",
    "Job",
    "JobRunner",
    "JsonFormatter",
    "RequestError",
    "ServeConfig",
    "Session",
    "SessionFactory",
    "add_serve_args",
    "check_bind",
    "cmd_serve",
    "configure_logging",
    "is_loopback",
    "parse_body",
    "read_token",
    "serve",
    "serve_config_from_args",
    "session_config_from_args",
]
