"""The IVS ensemble on onnxruntime: load, validate the artifact's contract, warm up, query.

The ONNX file is self-describing (docs/CONTRACTS.md, "ONNX ensemble"): its ``metadata_props["ivs"]``
JSON names the format, the input size, the subtask names, the number of members K and the query
hyperparameters (omega, kappa, lambda, rate). ``OnnxEnsemble`` checks all of it against what the
control loop needs before it answers a single query; any mismatch raises ``ModelContractError``
naming the file and the field, so a robot never starts with a model it cannot run.

Query rule (paper, eq. 3): the action is the mean over the first ``j`` members; terminate when at
least ``kappa`` of them give a termination probability ``>= omega``. Non-finite outputs (or
probabilities outside [0, 1]) make the output ``valid = False`` with ``terminate = False`` and a
zero ``mean_action``: the caller must hold.

Untrained heads: a model exported with ``ivs-train export --allow-partial`` lists in
``untrained_heads`` the subtasks whose head never saw a training frame (a picks-only store).
``OnnxEnsemble.untrained_heads`` exposes them; callers refuse to run those subtasks before anything
moves, and `OnnxEnsemble.query` answers them with ``valid = False`` (hold) regardless.

onnxruntime is imported only when a model is loaded; nothing here needs torch or onnx.
"""

from __future__ import annotations

import json
import logging
import math
import os
import stat
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from deploy.policy.uncertainty import N_FEATURES, SubtaskThresholds, Uncertainty

log = logging.getLogger(__name__)

# --- the model format (this reader owns it; train/export.py imports these) -------------------
FORMAT = "ivs-ensemble"
FORMAT_VERSION = 1  # what train/export.py writes
SUPPORTED_FORMAT_VERSIONS = (1,)
METADATA_KEY = "ivs"  # metadata_props key of the JSON document
IMAGE_INPUT = "image"
SUBTASK_INPUT = "subtask"
ACTION_OUTPUT = "action"
P_TERM_OUTPUT = "p_term"
#: The subtask input is an index into this list; a model must carry exactly this order.
SUBTASKS = ("pick", "place")
REQUIRED_SUBTASKS = SUBTASKS

# --- what this deploy lets a model ask for (docs/DEPLOY.md, "Limits") ------------------------
#: A model file sets the loop's pace; it may not set it beyond these, whatever it says.
MAX_RATE_HZ = 30.0  # corrective updates per second (the paper runs 10)
MIN_RATE_HZ = 1.0  # slower loops would sleep through the correction's time limit
MAX_LAMBDA_MM = 2.0  # one corrective step (the paper's lambda is 1 mm)
MIN_LAMBDA_MM = 0.05
#: The resulting commanded speed cap: one step per tick at the highest rate.
MAX_SPEED_MM_S = MAX_RATE_HZ * MAX_LAMBDA_MM
MAX_MEMBERS = 64
MAX_INPUT_PX = 1024  # crop height/width
MAX_NU_MM = 50.0
MAX_MODEL_BYTES = 1 << 30  # a bigger file is not an IVS ensemble
MAX_SCORE = 1e6  # an uncertainty threshold above this is no threshold
UNCERTAINTY_VERSIONS = (1,)


class ModelContractError(ValueError):
    """The model file does not match the contract the control loop needs; refuse to start."""


class ModelFileError(ModelContractError):
    """``--model`` is not a regular, readable, non-empty file."""


def read_model_file(path: str | Path, max_bytes: int = MAX_MODEL_BYTES) -> bytes:
    """The bytes of a model file, or ``ModelFileError``/``FileNotFoundError`` saying exactly
    what the path is instead (missing, a directory, a device, a FIFO, unreadable, empty, huge).

    Opened non-blocking so a FIFO cannot hang the caller; checked on the open descriptor.
    """
    where = f"model {path}"
    try:
        st = os.stat(path)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{where}: no such file") from e
    except OSError as e:
        raise ModelFileError(f"{where}: cannot stat it ({e.strerror})") from e
    _check_regular(st.st_mode, where)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except PermissionError as e:
        raise ModelFileError(f"{where}: is not readable (permission denied)") from e
    except OSError as e:
        raise ModelFileError(f"{where}: cannot open it ({e.strerror})") from e
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        _check_regular(st.st_mode, where)
        if st.st_size == 0:
            raise ModelFileError(f"{where}: is empty (0 bytes)")
        if st.st_size > max_bytes:
            raise ModelFileError(f"{where}: is {st.st_size} bytes, over the {max_bytes} limit")
        try:
            return f.read(max_bytes + 1)
        except OSError as e:
            raise ModelFileError(f"{where}: cannot read it ({e.strerror})") from e


def _check_regular(mode: int, where: str) -> None:
    if stat.S_ISREG(mode):
        return
    kind = (
        "a directory"
        if stat.S_ISDIR(mode)
        else "a FIFO (named pipe)"
        if stat.S_ISFIFO(mode)
        else "a character device"
        if stat.S_ISCHR(mode)
        else "a block device"
        if stat.S_ISBLK(mode)
        else "a socket"
        if stat.S_ISSOCK(mode)
        else "not a regular file"
    )
    raise ModelFileError(f"{where}: is {kind}, not a regular model file")


@dataclass(frozen=True)
class EnsembleOutput:
    """One ensemble query."""

    actions: np.ndarray  # (j, 2) float, per-member action (mm, robot base frame)
    p_term: np.ndarray  # (j,) float, per-member termination probability
    mean_action: np.ndarray  # (2,) mean over members; zeros when not valid
    terminate: bool  # at least kappa members with p_term >= omega (never when not valid)
    votes: int = 0  # members with p_term >= omega
    valid: bool = True  # False if any output was NaN/Inf or a probability outside [0, 1]
    # The safety signal (deploy/policy/uncertainty.py); None when the model carries no thresholds.
    disagreement: float | None = None  # members' disagreement score (None: not scored)
    ood: float | None = None  # crop's distance from the training crops (None: not scored)
    uncertain: bool | None = None  # a score above its fitted threshold (None: no signal)


def vote(actions: np.ndarray, p_term: np.ndarray, omega: float, kappa: int) -> EnsembleOutput:
    """Combine per-member outputs by the paper's rule (mean action; >= kappa votes at omega)."""
    actions = np.asarray(actions, dtype=np.float64).reshape(-1, 2)
    p_term = np.asarray(p_term, dtype=np.float64).reshape(-1)
    valid = bool(
        actions.shape[0] == p_term.shape[0]
        and actions.shape[0] > 0
        and np.isfinite(actions).all()
        and np.isfinite(p_term).all()
        and (p_term >= 0.0).all()
        and (p_term <= 1.0).all()
    )
    if not valid:
        return EnsembleOutput(actions, p_term, np.zeros(2), False, 0, False)
    votes = int(np.count_nonzero(p_term >= omega))
    return EnsembleOutput(actions, p_term, actions.mean(axis=0), votes >= kappa, votes, True)


@dataclass(frozen=True)
class EnsembleMetadata:
    """The validated ``ivs`` metadata of an exported ensemble."""

    format_version: int
    input_name: str
    height: int
    width: int
    channels: int
    subtasks: tuple[str, ...]
    members: int  # K, members in the graph
    preprocess: dict[str, Any]  # PreprocessConfig as a dict
    lambda_mm: float
    nu_mm: float | None
    omega: float
    kappa: int
    rate_hz: float
    data_fingerprint: str | None = None
    git_rev: str | None = None
    created: str | None = None
    train: dict[str, Any] = field(default_factory=dict)
    uncertainty: Uncertainty | None = None  # the safety signal's thresholds (None: no signal)
    untrained_heads: tuple[str, ...] = ()  # subtasks whose head never trained (--allow-partial)
    raw: dict[str, Any] = field(default_factory=dict, repr=False)


def _need(d: Mapping[str, Any], key: str, where: str, prefix: str = "") -> Any:
    if key not in d:
        raise ModelContractError(f"{where}: metadata field '{prefix}{key}' is missing")
    return d[key]


def _int(value: Any, name: str, where: str, lo: int, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise ModelContractError(f"{where}: '{name}' must be an integer >= {lo}, got {value!r}")
    if hi is not None and value > hi:
        raise ModelContractError(f"{where}: '{name}' must be <= {hi}, got {value!r}")
    return value


def _float(value: Any, name: str, where: str, lo: float, hi: float, lo_open: bool = True) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        bracket = "(" if lo_open else "["
        raise ModelContractError(
            f"{where}: '{name}' must be a number in {bracket}{lo}, {hi}], got {value!r}"
        )
    return float(value)


def _limited(value: Any, name: str, where: str, lo: float, hi: float, limit: str) -> float:
    """A number the robot's pace depends on: refused above this deploy's limit, named."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok:
        raise ModelContractError(f"{where}: '{name}' must be a number, got {value!r}")
    if not lo <= value <= hi:
        raise ModelContractError(
            f"{where}: '{name}' is {value!r}, outside this deploy's limit {lo}..{hi} "
            f"({limit}; docs/DEPLOY.md, Limits)"
        )
    return float(value)


def _str(value: Any, name: str, where: str, optional: bool = True) -> str | None:
    if value is None and optional:
        return None
    if not isinstance(value, str):
        raise ModelContractError(f"{where}: '{name}' must be a string, got {value!r}")
    return value


def _obj(value: Any, name: str, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ModelContractError(f"{where}: '{name}' must be a JSON object, got {value!r}")
    return value


def _parse_input(inp: Any, where: str) -> tuple[str, int, int, int]:
    inp = _obj(inp, "input", where)
    name = _need(inp, "name", where, "input.")
    if name != IMAGE_INPUT:
        raise ModelContractError(f"{where}: input.name is {name!r}, expected {IMAGE_INPUT!r}")
    height = _int(_need(inp, "height", where, "input."), "input.height", where, 1, MAX_INPUT_PX)
    width = _int(_need(inp, "width", where, "input."), "input.width", where, 1, MAX_INPUT_PX)
    channels = _int(_need(inp, "channels", where, "input."), "input.channels", where, 1)
    if channels != 3:
        raise ModelContractError(f"{where}: input.channels is {channels}, expected 3 (RGB)")
    if inp.get("dtype", "uint8") != "uint8":
        raise ModelContractError(f"{where}: input.dtype is {inp.get('dtype')!r}, expected 'uint8'")
    if inp.get("layout", "NHWC") != "NHWC":
        raise ModelContractError(f"{where}: input.layout is {inp.get('layout')!r}, expected 'NHWC'")
    return name, height, width, channels


def _parse_matrix(value: Any, name: str, where: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ModelContractError(f"{where}: '{name}' must be numbers of shape {shape}") from e
    if a.shape != shape or not np.isfinite(a).all() or np.abs(a).max(initial=0.0) > MAX_SCORE:
        raise ModelContractError(
            f"{where}: '{name}' must be finite numbers of shape {shape}, got shape {a.shape}"
        )
    return a


def _parse_uncertainty(
    value: Any, where: str, subtasks: Sequence[str], preprocess: Mapping[str, Any]
) -> Uncertainty:
    """The optional ``uncertainty`` block (docs/CONTRACTS.md): every field checked, named."""
    u = _obj(value, "uncertainty", where)
    version = _need(u, "version", where, "uncertainty.")
    if isinstance(version, bool) or version not in UNCERTAINTY_VERSIONS:
        raise ModelContractError(
            f"{where}: uncertainty.version {version!r} is not supported "
            f"(supported: {list(UNCERTAINTY_VERSIONS)})"
        )
    quantile = _float(
        _need(u, "quantile", where, "uncertainty."), "uncertainty.quantile", where, 0.0, 1.0
    )
    gate = _float(
        _need(u, "p_term_gate", where, "uncertainty."), "uncertainty.p_term_gate", where, 0.0, 1.0
    )
    bg = _parse_matrix(
        _need(u, "background", where, "uncertainty."), "uncertainty.background", where, (3,)
    )
    if not ((bg >= 0) & (bg <= 255) & (bg == np.round(bg))).all():
        raise ModelContractError(f"{where}: 'uncertainty.background' must be 3 integers 0..255")
    background = (int(bg[0]), int(bg[1]), int(bg[2]))
    pre_bg = preprocess.get("background")
    if pre_bg is not None and [int(c) for c in pre_bg] != list(background):
        raise ModelContractError(
            f"{where}: 'uncertainty.background' {list(background)} is not the preprocess "
            f"background {list(pre_bg)}"
        )
    per = _obj(_need(u, "subtasks", where, "uncertainty."), "uncertainty.subtasks", where)
    out: dict[str, SubtaskThresholds] = {}
    for name in subtasks:
        pre = f"uncertainty.subtasks.{name}"
        d = _obj(_need(per, name, where, "uncertainty.subtasks."), pre, where)
        dis = _float(
            _need(d, "disagreement_threshold", where, pre + "."),
            pre + ".disagreement_threshold", where, 0.0, MAX_SCORE, lo_open=False,
        )  # fmt: skip
        ood = _float(
            _need(d, "ood_threshold", where, pre + "."),
            pre + ".ood_threshold", where, 0.0, MAX_SCORE, lo_open=False,
        )  # fmt: skip
        mean = _parse_matrix(
            _need(d, "feature_mean", where, pre + "."), pre + ".feature_mean", where, (N_FEATURES,)
        )
        cov = _parse_matrix(
            _need(d, "feature_cov", where, pre + "."),
            pre + ".feature_cov", where, (N_FEATURES, N_FEATURES),
        )  # fmt: skip
        if not np.allclose(cov, cov.T, rtol=1e-6, atol=1e-12):
            raise ModelContractError(f"{where}: '{pre}.feature_cov' is not symmetric")
        try:
            np.linalg.cholesky(cov)
            inv = np.linalg.inv(cov)
        except np.linalg.LinAlgError as e:
            raise ModelContractError(
                f"{where}: '{pre}.feature_cov' is not positive definite"
            ) from e
        out[name] = SubtaskThresholds(dis, ood, mean, inv)
    return Uncertainty(quantile, gate, background, out, dict(u))


def parse_metadata(
    raw: str | Mapping[str, Any],
    where: str = "model",
    required_subtasks: Sequence[str] = SUBTASKS,
) -> EnsembleMetadata:
    """Parse and validate the ``ivs`` metadata JSON (or dict). Raises ``ModelContractError``
    naming the field. ``subtasks`` must equal ``required_subtasks`` in order (the graph's
    subtask input indexes it); ``rate_hz`` and ``lambda_mm`` must be within this deploy's
    limits (``MAX_RATE_HZ``, ``MAX_LAMBDA_MM``)."""
    if isinstance(raw, str):
        try:
            d = json.loads(raw)
        except (json.JSONDecodeError, RecursionError) as e:
            raise ModelContractError(f"{where}: 'ivs' metadata is not valid JSON ({e})") from e
    else:
        d = dict(raw)
    if not isinstance(d, dict):
        raise ModelContractError(f"{where}: 'ivs' metadata must be a JSON object")
    fmt = _need(d, "format", where)
    if fmt != FORMAT:
        raise ModelContractError(f"{where}: format is {fmt!r}, expected {FORMAT!r}")
    version = _need(d, "format_version", where)
    if isinstance(version, bool) or version not in SUPPORTED_FORMAT_VERSIONS:
        raise ModelContractError(
            f"{where}: format_version {version!r} is not supported by this deploy "
            f"(supported: {list(SUPPORTED_FORMAT_VERSIONS)}); re-export the model or upgrade deploy"
        )
    name, height, width, channels = _parse_input(_need(d, "input", where), where)
    subtasks = _need(d, "subtasks", where)
    if subtasks != list(required_subtasks):
        raise ModelContractError(
            f"{where}: 'subtasks' is {subtasks!r}, expected exactly {list(required_subtasks)} "
            "(the subtask input indexes this list, so the order matters)"
        )
    members = _int(_need(d, "members", where), "members", where, 1, MAX_MEMBERS)
    preprocess = _obj(_need(d, "preprocess", where), "preprocess", where)
    lambda_mm = _limited(
        _need(d, "lambda_mm", where),
        "lambda_mm",
        where,
        MIN_LAMBDA_MM,
        MAX_LAMBDA_MM,
        "one corrective step, mm",
    )
    nu = d.get("nu_mm")
    nu_mm = None if nu is None else _float(nu, "nu_mm", where, 0.0, MAX_NU_MM, lo_open=False)
    omega = _float(_need(d, "omega", where), "omega", where, 0.0, 1.0)
    kappa = _int(_need(d, "kappa", where), "kappa", where, 1, members)
    rate_hz = _limited(
        d.get("rate_hz", 10.0), "rate_hz", where, MIN_RATE_HZ, MAX_RATE_HZ, "updates per second"
    )
    train = d.get("train")
    untrained = d.get("untrained_heads", [])
    if not isinstance(untrained, list) or any(u not in subtasks for u in untrained):
        raise ModelContractError(
            f"{where}: 'untrained_heads' must be a list of subtasks from {subtasks}, got"
            f" {untrained!r}"
        )
    unc = d.get("uncertainty")
    uncertainty = None if unc is None else _parse_uncertainty(unc, where, subtasks, preprocess)
    return EnsembleMetadata(
        format_version=int(version),
        input_name=name,
        height=height,
        width=width,
        channels=channels,
        subtasks=tuple(subtasks),
        members=members,
        preprocess=dict(preprocess),
        lambda_mm=lambda_mm,
        nu_mm=nu_mm,
        omega=omega,
        kappa=kappa,
        rate_hz=rate_hz,
        data_fingerprint=_str(d.get("data_fingerprint"), "data_fingerprint", where),
        git_rev=_str(d.get("git_rev"), "git_rev", where),
        created=_str(d.get("created"), "created", where),
        train={} if train is None else dict(_obj(train, "train", where)),
        uncertainty=uncertainty,
        untrained_heads=tuple(untrained),
        raw=d,
    )


def default_kappa(meta_kappa: int, meta_members: int, members: int) -> int:
    """kappa for the first ``members`` of a K-member ensemble: the metadata's kappa when all are
    used, otherwise the same fraction of the members rounded up (K=4, kappa=3: j=2 -> 2, j=1 -> 1).
    """
    if members == meta_members:
        return meta_kappa
    return max(1, min(members, math.ceil(meta_kappa * members / meta_members - 1e-9)))


def _import_onnxruntime() -> Any:
    try:
        import onnxruntime
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError(
            "OnnxEnsemble needs onnxruntime: pip install 'ivs[deploy]' (or pip install onnxruntime)"
        ) from e
    return onnxruntime


def _static_dim(dim: Any) -> int | None:
    return dim if isinstance(dim, int) and not isinstance(dim, bool) and dim > 0 else None


class OnnxEnsemble:
    """An exported IVS ensemble run with onnxruntime on the CPU.

    Args:
        path: the ``.onnx`` file written by ``train/export.py``.
        members: use the first ``j`` members (None: all K). Must be 1..K.
        threads: onnxruntime intra-op threads (1 is plenty at 10 Hz: docs/DEPLOY.md).
        omega, kappa: override the metadata's termination threshold and vote count.
        warmup: queries run at load time so the first real query is not slow.
        required_subtasks: the subtask list the model must carry, in this order.
    """

    def __init__(
        self,
        path: str | Path,
        members: int | None = None,
        threads: int = 1,
        omega: float | None = None,
        kappa: int | None = None,
        warmup: int = 3,
        required_subtasks: Sequence[str] = SUBTASKS,
        providers: Sequence[str] = ("CPUExecutionProvider",),
    ) -> None:
        self.path = Path(path)
        where = f"model {self.path}"
        data = read_model_file(self.path)
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads must be an integer >= 1, got {threads!r}")
        ort = _import_onnxruntime()
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self._session = ort.InferenceSession(data, sess_options=opts, providers=list(providers))
        except Exception as e:  # onnxruntime raises its own exception types
            raise ModelContractError(f"{where}: onnxruntime cannot load it ({e})") from e
        raw = self._session.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
        if raw is None:
            raise ModelContractError(
                f"{where}: no '{METADATA_KEY}' metadata; not an IVS ensemble from train/export.py"
            )
        self.metadata = parse_metadata(raw, where, required_subtasks)
        self._check_graph(where)
        k = self.metadata.members
        if members is None:
            members = k
        if isinstance(members, bool) or not isinstance(members, int) or not 1 <= members <= k:
            raise ModelContractError(f"{where}: members must be 1..{k} (the model has {k})")
        self.members = members
        self.omega = self.metadata.omega if omega is None else float(omega)
        if not 0.0 < self.omega <= 1.0:
            raise ValueError(f"omega must be in (0, 1], got {omega!r}")
        self.kappa = default_kappa(self.metadata.kappa, k, members) if kappa is None else kappa
        if isinstance(self.kappa, bool) or not isinstance(self.kappa, int):
            raise ValueError(f"kappa must be an integer, got {kappa!r}")
        if not 1 <= self.kappa <= members:
            raise ValueError(f"kappa must be in 1..{members} (members used), got {self.kappa}")
        self.threads = threads
        self._subtask_index = {name: i for i, name in enumerate(self.metadata.subtasks)}
        if self.metadata.uncertainty is not None and members != k:
            log.warning(
                "%s: using %d of %d members; the disagreement thresholds were fitted on all %d, "
                "so only the crop OOD score flags uncertainty",
                self.path, members, k, k,
            )  # fmt: skip
        self.warmup_ms = self._warmup(warmup)
        log.info(
            "loaded %s: %d/%d members, omega %.2f, kappa %d, lambda %.2f mm, %.1f Hz, "
            "input %dx%d, warm-up %.1f ms",
            self.path,
            self.members,
            k,
            self.omega,
            self.kappa,
            self.lambda_mm,
            self.rate_hz,
            self.metadata.height,
            self.metadata.width,
            self.warmup_ms,
        )

    # --- what the controller reads -------------------------------------------------------
    @property
    def input_size(self) -> tuple[int, int]:
        """(height, width) of the crops the model takes."""
        return self.metadata.height, self.metadata.width

    @property
    def lambda_mm(self) -> float:
        return self.metadata.lambda_mm

    @property
    def rate_hz(self) -> float:
        return self.metadata.rate_hz

    @property
    def subtasks(self) -> tuple[str, ...]:
        return self.metadata.subtasks

    @property
    def untrained_heads(self) -> frozenset[str]:
        """Subtasks whose head never trained (the metadata's ``untrained_heads``): never run
        them; `query` answers them with ``valid = False``."""
        return frozenset(self.metadata.untrained_heads)

    @property
    def preprocess_config(self) -> dict[str, Any]:
        """The PreprocessConfig (as a dict) the model was trained with."""
        return dict(self.metadata.preprocess)

    def describe(self) -> dict[str, Any]:
        """A JSON-ready summary for status pages and result files."""
        m = self.metadata
        return {
            "path": str(self.path),
            "members": self.members,
            "members_in_model": m.members,
            "omega": self.omega,
            "kappa": self.kappa,
            "lambda_mm": m.lambda_mm,
            "nu_mm": m.nu_mm,
            "rate_hz": m.rate_hz,
            "input": [m.height, m.width, m.channels],
            "subtasks": list(m.subtasks),
            "threads": self.threads,
            "format_version": m.format_version,
            "data_fingerprint": m.data_fingerprint,
            "git_rev": m.git_rev,
            "created": m.created,
            "warmup_ms": self.warmup_ms,
            "uncertainty": self.uncertainty_summary(),
            "untrained_heads": sorted(m.untrained_heads),
        }

    @property
    def has_uncertainty(self) -> bool:
        """Whether the model carries the safety signal's thresholds."""
        return self.metadata.uncertainty is not None

    def uncertainty_summary(self) -> dict[str, Any] | None:
        """Thresholds of the safety signal (None: the model has none)."""
        u = self.metadata.uncertainty
        if u is None:
            return None
        return {
            "quantile": u.quantile,
            "p_term_gate": u.p_term_gate,
            "disagreement": self.members == self.metadata.members,
            "thresholds": {
                k: {"disagreement": v.disagreement, "ood": v.ood} for k, v in u.subtasks.items()
            },
        }

    # --- queries ---------------------------------------------------------------------------
    def subtask_index(self, subtask: str | int) -> int:
        if isinstance(subtask, str):
            if subtask not in self._subtask_index:
                raise ValueError(f"unknown subtask {subtask!r}; the model knows {self.subtasks}")
            return self._subtask_index[subtask]
        if isinstance(subtask, (int, np.integer)) and 0 <= int(subtask) < len(self.subtasks):
            return int(subtask)
        raise ValueError(f"unknown subtask {subtask!r}; the model knows {self.subtasks}")

    def raw(self, crops: np.ndarray, subtasks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Run the graph on a batch: crops uint8 (N, H, W, 3), subtasks int64 (N,).
        Returns all K members: action (K, N, 2) and p_term (K, N)."""
        action, p_term = self._session.run(
            [ACTION_OUTPUT, P_TERM_OUTPUT],
            {IMAGE_INPUT: crops, SUBTASK_INPUT: subtasks},
        )
        return np.asarray(action), np.asarray(p_term)

    def query(self, crop: np.ndarray, subtask: str | int) -> EnsembleOutput:
        """Query the first ``members`` members on one preprocessed crop (uint8 (H, W, 3))."""
        h, w = self.input_size
        if not isinstance(crop, np.ndarray) or crop.dtype != np.uint8 or crop.shape != (h, w, 3):
            got = (
                f"{crop.dtype} {crop.shape}"
                if isinstance(crop, np.ndarray)
                else type(crop).__name__
            )
            raise ValueError(f"crop must be uint8 ({h}, {w}, 3), got {got}")
        idx = self.subtask_index(subtask)
        if self.subtasks[idx] in self.metadata.untrained_heads:
            log.error(
                "%s: the %s head never trained (exported with --allow-partial): holding",
                self.path, self.subtasks[idx],
            )  # fmt: skip
            return EnsembleOutput(np.zeros((0, 2)), np.zeros(0), np.zeros(2), False, 0, False)
        action, p_term = self.raw(np.ascontiguousarray(crop)[None], np.array([idx], dtype=np.int64))
        j = self.members
        if action.shape[:2] != (self.metadata.members, 1) or p_term.shape[:2] != (
            self.metadata.members,
            1,
        ):
            log.error("model output shapes %s, %s break the contract", action.shape, p_term.shape)
            return EnsembleOutput(np.zeros((0, 2)), np.zeros(0), np.zeros(2), False, 0, False)
        out = vote(action[:j, 0, :], p_term[:j, 0], self.omega, self.kappa)
        unc = self.metadata.uncertainty
        if unc is None or not out.valid:
            return out
        dis, ood, flagged = unc.score(
            self.subtasks[idx], crop, out.actions, out.p_term, self.lambda_mm,
            use_disagreement=self.members == self.metadata.members,
        )  # fmt: skip
        return replace(out, disagreement=dis, ood=ood, uncertain=flagged)

    # --- internals ---------------------------------------------------------------------------
    def _check_graph(self, where: str) -> None:
        m = self.metadata
        inputs = {i.name: i for i in self._session.get_inputs()}
        outputs = {o.name: o for o in self._session.get_outputs()}
        for name, dtype in ((IMAGE_INPUT, "tensor(uint8)"), (SUBTASK_INPUT, "tensor(int64)")):
            if name not in inputs:
                raise ModelContractError(f"{where}: graph has no input '{name}' ({list(inputs)})")
            if inputs[name].type != dtype:
                raise ModelContractError(
                    f"{where}: input '{name}' is {inputs[name].type}, expected {dtype}"
                )
        shape = list(inputs[IMAGE_INPUT].shape)
        if len(shape) != 4:
            raise ModelContractError(f"{where}: input '{IMAGE_INPUT}' has rank {len(shape)} != 4")
        for axis, want in ((1, m.height), (2, m.width), (3, m.channels)):
            got = _static_dim(shape[axis])
            if got is not None and got != want:
                raise ModelContractError(
                    f"{where}: input '{IMAGE_INPUT}' shape {shape} does not match the metadata "
                    f"input size ({m.height}, {m.width}, {m.channels})"
                )
        for name, rank in ((ACTION_OUTPUT, 3), (P_TERM_OUTPUT, 2)):
            if name not in outputs:
                raise ModelContractError(f"{where}: graph has no output '{name}' ({list(outputs)})")
            oshape = list(outputs[name].shape)
            if len(oshape) != rank:
                raise ModelContractError(
                    f"{where}: output '{name}' has rank {len(oshape)} != {rank}"
                )
            k = _static_dim(oshape[0])
            if k is not None and k != m.members:
                raise ModelContractError(
                    f"{where}: output '{name}' has {k} members, metadata says {m.members}"
                )
        last = _static_dim(list(outputs[ACTION_OUTPUT].shape)[2])
        if last is not None and last != 2:
            raise ModelContractError(f"{where}: output '{ACTION_OUTPUT}' last dim is {last} != 2")

    def _warmup(self, n: int) -> float:
        """Run ``n`` queries per subtask on a blank crop; return the last latency (ms)."""
        h, w = self.input_size
        crop = np.zeros((h, w, 3), dtype=np.uint8)
        last = 0.0
        for _ in range(max(0, n)):
            for name in self.subtasks:
                if name in self.metadata.untrained_heads:
                    continue
                t = time.perf_counter()
                self.query(crop, name)
                last = (time.perf_counter() - t) * 1e3
        return last
