"""The daemon's settings (``ServeConfig``) and the bind rule: loopback, or a token.

Limits on requests and connections live here too; docs/DEPLOY.md ("The daemon", "Limits")
lists them for operators.
"""

from __future__ import annotations

import ipaddress
import math
import os
from dataclasses import dataclass

TOKEN_ENV = "IVS_DEPLOY_TOKEN"
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1", "[::1]")


class DaemonConfigError(ValueError):
    """The daemon refuses to start with this configuration."""


@dataclass(frozen=True)
class ServeConfig:
    """Daemon settings (the session is built separately, from the model and backend options)."""

    host: str = "127.0.0.1"  # bind address; anything but loopback needs a token
    port: int = 8765  # TCP port (0: any free port)
    token: str | None = None  # bearer token; required off loopback
    max_body_bytes: int = 16 * 1024  # larger request bodies get 413
    max_json_depth: int = 8  # deeper nesting of arrays/objects in a body gets 400
    request_timeout_s: float = 2.0  # longest wait for one read from (or write to) the client
    request_deadline_s: float = 5.0  # the whole request (line, headers, body) must arrive by then
    max_head_bytes: int = 16 * 1024  # a request line + headers longer than this get 414/431
    #: connections whose request is still arriving (read by one selector thread, holding no
    #: worker); when full, the one waiting longest is dropped to make room for a new one
    max_pending: int = 1024
    max_connections: int = 128  # whole requests handled at once (worker threads)
    reserve_connections: int = 16  # workers only /health and /abort may use
    backlog: int = 512  # listen queue (a burst waits here instead of in SYN retries)
    wait_timeout_s: float = 600.0  # longest a "wait": true request blocks
    #: after /abort (or SIGTERM) a job whose worker has not returned by then is given up: the
    #: robot was told to hold, motion is refused (503) until the worker comes back
    abort_grace_s: float = 1.0
    shutdown_timeout_s: float = 5.0  # how long shutdown waits for an aborted job to return
    max_seed: int = 2**31 - 1  # valid seeds are 0..max_seed
    history: int = 50  # finished jobs kept for /jobs
    #: the job journal's folder (None: the log file's folder; no journal without either)
    state_dir: str | None = None
    log_json: bool = True  # serve(): JSON-lines logs on stderr (or log_file)
    log_file: str | None = None  # serve(): append logs here instead of stderr
    log_level: str = "INFO"
    log_max_bytes: int = 10 * 1024 * 1024  # log_file rotates at this size ...
    log_backups: int = 5  # ... keeping this many old files (deploy.jsonl.1 ... .5)
    #: request lines logged per log_interval_s and kind (refused, unauthenticated, answered);
    #: the rest are counted in one "requests not logged" line per interval. Motion requests and
    #: /abort that were accepted are always logged.
    log_burst: int = 20
    log_interval_s: float = 10.0

    def __post_init__(self) -> None:
        if isinstance(self.port, bool) or not isinstance(self.port, int):
            raise ValueError(f"port must be an integer, got {self.port!r}")
        if not (0 <= self.port <= 65535):
            raise ValueError(f"port must be 0..65535, got {self.port}")
        if self.token is not None and len(self.token) < 16:
            raise ValueError("the token must be at least 16 characters")
        if self.max_body_bytes < 2:
            raise ValueError("max_body_bytes must be >= 2")
        for name in (
            "max_json_depth",
            "max_connections",
            "max_pending",
            "backlog",
            "history",
            "log_burst",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"ServeConfig.{name} must be an integer >= 1, got {v!r}")
        if self.backlog < 128:
            raise ValueError(f"ServeConfig.backlog must be >= 128, got {self.backlog}")
        if self.reserve_connections < 0:
            raise ValueError("ServeConfig.reserve_connections must be >= 0")
        if isinstance(self.max_head_bytes, bool) or not isinstance(self.max_head_bytes, int):
            raise ValueError(
                f"ServeConfig.max_head_bytes must be an integer: {self.max_head_bytes!r}"
            )
        if self.max_head_bytes < 1024:
            raise ValueError(
                f"ServeConfig.max_head_bytes must be >= 1024, got {self.max_head_bytes}"
            )
        if isinstance(self.log_max_bytes, bool) or not isinstance(self.log_max_bytes, int):
            raise ValueError(
                f"ServeConfig.log_max_bytes must be an integer: {self.log_max_bytes!r}"
            )
        if self.log_max_bytes < 4096:
            raise ValueError(f"ServeConfig.log_max_bytes must be >= 4096, got {self.log_max_bytes}")
        b = self.log_backups
        if isinstance(b, bool) or not isinstance(b, int) or not 1 <= b <= 100:
            raise ValueError(f"ServeConfig.log_backups must be an integer in 1..100, got {b!r}")
        if self.state_dir is not None and (
            not isinstance(self.state_dir, str) or not self.state_dir
        ):
            raise ValueError(f"ServeConfig.state_dir must be a folder path, got {self.state_dir!r}")
        for name in (
            "request_timeout_s",
            "request_deadline_s",
            "wait_timeout_s",
            "abort_grace_s",
            "shutdown_timeout_s",
            "log_interval_s",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"ServeConfig.{name} must be a positive number, got {v!r}")
        if self.log_level.upper() not in ("DEBUG", "INFO", "WARNING", "ERROR"):
            raise ValueError(f"log_level must be DEBUG, INFO, WARNING or ERROR: {self.log_level!r}")

    @property
    def journal_dir(self) -> str | None:
        """Where the job journal lives: ``state_dir``, else the log file's folder, else None."""
        if self.state_dir:
            return self.state_dir
        if self.log_file:
            return os.path.dirname(os.path.abspath(self.log_file))
        return None


def is_loopback(host: str) -> bool:
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_bind(cfg: ServeConfig) -> None:
    """Refuse to listen beyond loopback without a token."""
    if not is_loopback(cfg.host) and not cfg.token:
        raise DaemonConfigError(
            f"refusing to bind {cfg.host!r} without a token: set {TOKEN_ENV} or --token-file, "
            "or bind 127.0.0.1"
        )
