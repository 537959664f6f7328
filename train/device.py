"""Where a training step runs: the device, its numeric precision, and the CPU allocator setting.

* ``resolve_device("auto" | "cpu" | "cuda")``: ``auto`` is CUDA when torch sees a GPU, else the
  CPU; ``cuda`` without a GPU is an error that says so (and why, for a CPU-only torch build).
* ``resolve_precision(precision, device)``: ``auto`` is mixed precision where the hardware
  computes it natively: on CUDA bf16 autocast where the GPU supports it, else fp16 autocast
  with a gradient scaler; on a CPU with AMX tiles (Intel Sapphire Rapids and later) bf16
  autocast, whose held-out metrics equal fp32's (docs/TRAINING.md); on any other CPU fp32.
  Parameters, optimizer state and checkpoints stay fp32 in every case, so an export (always
  from the CPU copy of the weights) is the same graph whatever trained it.
* ``keep_freed_memory()``: while training on the CPU, glibc's malloc returns every large block
  (above 32 MiB it always uses ``mmap``) to the kernel when torch frees it, so each step's
  activations and gradients are fresh pages that the kernel zero-fills on first touch. That page
  faulting cost a third to a half of a step (docs/TRAINING.md); the context manager keeps freed
  memory in the heap for reuse, and on exit returns it and sets glibc's thresholds back to
  where its own adjustment settles. A no-op off glibc.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import logging
import sys
from collections.abc import Iterator
from dataclasses import dataclass

import torch

log = logging.getLogger(__name__)

__all__ = [
    "DEVICES",
    "PRECISIONS",
    "DeviceError",
    "StepPrecision",
    "cpu_has_amx",
    "keep_freed_memory",
    "resolve_device",
    "resolve_precision",
]

DEVICES = ("auto", "cpu", "cuda")
PRECISIONS = ("auto", "fp32", "bf16", "fp16")

# glibc mallopt parameters (malloc.h). On exit the thresholds are set to where glibc's own
# adjustment (off once mallopt has been called) settles in a process that frees large blocks:
# mmap above 32 MiB, trim above twice that.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_MMAP_MAX = -1, -3, -4
_MMAP_MAX, _MMAP_THRESHOLD = 65536, 32 << 20


class DeviceError(RuntimeError):
    """The requested device or precision cannot be used here."""


@dataclass(frozen=True)
class StepPrecision:
    """How the forward pass of a training step computes."""

    name: str  # "fp32", "bf16" or "fp16"
    autocast_dtype: torch.dtype | None  # None: no autocast (fp32)
    grad_scaler: bool  # fp16 needs a gradient scaler so small gradients do not flush to zero


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA if torch sees a GPU, else CPU; ``cuda`` without one -> DeviceError."""
    if name not in DEVICES:
        raise ValueError(f"device must be one of {DEVICES}, got {name!r}")
    has_cuda = torch.cuda.is_available()
    if name == "auto":
        return torch.device("cuda" if has_cuda else "cpu")
    if name == "cuda" and not has_cuda:
        why = (
            "this torch is a CPU-only build (torch.version.cuda is None)"
            if torch.version.cuda is None
            else "torch sees no CUDA device (driver missing, or CUDA_VISIBLE_DEVICES hides it)"
        )
        raise DeviceError(f"--device cuda: no CUDA GPU available: {why}; use --device cpu")
    return torch.device(name)


def resolve_precision(name: str, device: torch.device) -> StepPrecision:
    """The step precision for ``name`` on ``device`` (see the module docstring)."""
    if name not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {name!r}")
    if name == "auto":
        if device.type == "cuda":
            name = "bf16" if torch.cuda.is_bf16_supported() else "fp16"
        else:
            name = "bf16" if cpu_has_amx() else "fp32"
    if name == "fp32":
        return StepPrecision("fp32", None, False)
    if name == "fp16" and device.type != "cuda":
        raise DeviceError("precision fp16 needs CUDA (CPU fp16 training is not supported)")
    if name == "bf16":
        return StepPrecision("bf16", torch.bfloat16, False)
    return StepPrecision("fp16", torch.float16, True)


def cpu_has_amx() -> bool:
    """Whether this CPU has AMX tiles (bf16 matrix units that oneDNN's convolutions use).

    Without them bf16 convolutions are emulated and slower than fp32, so ``auto`` keeps fp32.
    """
    probe = getattr(torch.cpu, "_is_amx_tile_supported", None)
    try:
        return bool(probe()) if probe is not None else False
    except RuntimeError:
        return False


def _glibc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.gnu_get_libc_version  # noqa: B018  (only glibc has it)
    except (OSError, AttributeError):
        return None
    return libc


@contextlib.contextmanager
def keep_freed_memory() -> Iterator[None]:
    """Keep memory torch frees in the process heap while the block runs (see module docstring)."""
    libc = _glibc()
    if libc is None:
        yield
        return
    ok = libc.mallopt(_M_MMAP_MAX, 0) == 1 and libc.mallopt(_M_TRIM_THRESHOLD, 1 << 30) == 1
    log.debug("malloc: keep freed memory %s", "on" if ok else "refused")
    try:
        yield
    finally:
        libc.mallopt(_M_MMAP_MAX, _MMAP_MAX)
        libc.mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)
        libc.mallopt(_M_TRIM_THRESHOLD, 2 * _MMAP_THRESHOLD)
        libc.malloc_trim(0)
