"""Supervision extraction from one demonstration's positions, exactly as in the paper.

For a trajectory of waypoints ``p_0 .. p_T`` (encoder x, y in mm):

* Corrective action (paper, "Corrective Action Extraction")::

      a_t = lambda * (p_t' - p_t) / ||p_t' - p_t||
      t'  = min({t'' > t : ||p_t'' - p_t|| >= lambda} U {T})

  i.e. a vector of length ``lambda`` towards the first later waypoint at least ``lambda`` away,
  or towards the last waypoint when no later waypoint is that far. The direction is normalised
  to length ``lambda`` even when the last waypoint is closer than ``lambda`` (as the formula
  says).

* Termination (paper, "Terminal Condition Extraction")::

      phi_t = 1{ ||p_T - p_t|| <= nu }

**Our definition where the paper's formula is undefined.** When ``p_t' = p_t`` (within
``ZERO_MM``) the direction does not exist. By construction this only happens when ``t' = T``
and ``p_t`` sits on the final position: at the last waypoint itself, or anywhere in a
trajectory whose remaining waypoints never leave ``p_t`` by ``lambda`` and end where it
started (a trajectory that never moves, a repeated final position). There we define the action
as the zero vector ("stay"); the termination label is then necessarily 1 because
``||p_T - p_t|| = 0 <= nu``. The returned ``moving`` mask tells those frames apart
(``False`` = zero action by this rule).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "LAMBDA_MM",
    "NU_MM",
    "ZERO_MM",
    "Labels",
    "action_labels",
    "extract",
    "target_indices",
    "term_labels",
]

LAMBDA_MM = 1.0
"""lambda: length of a corrective action (mm), the paper's 1 mm."""
NU_MM = 1.25
"""nu: termination radius around the final position (mm). The paper used 2 mm; in the
simulator, place demonstrations end when the block looks within 0.8-1.6 mm of the peg
(collect.operators.SupervisorConfig) and a drop seats within 2.95 mm (sim2d.geometry),
so 2 mm labels frames up to 3.6 mm off "done" that would not seat, while 1.25 mm keeps every
"done" frame within 2.85 mm, and is what lets the paper's termination rule (omega 0.7,
kappa 3) work (docs/WORLD.md has the development-seed table)."""
ZERO_MM = 1e-6
"""Distances at or below this count as zero (no direction defined)."""


@dataclass(frozen=True)
class Labels:
    """Per-waypoint supervision of one trajectory of length N = T + 1."""

    action: np.ndarray  # float32 (N, 2) mm, length lambda or 0
    term: np.ndarray  # float32 (N,) in {0, 1}
    moving: np.ndarray  # bool (N,): False where the action is zero by definition


def _check_positions(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 1:
        raise ValueError(f"positions must be (N >= 1, 2), got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("positions must be finite")
    return p


def target_indices(p: np.ndarray, lam: float = LAMBDA_MM) -> np.ndarray:
    """t' for every t: the first later index at least ``lam`` away from ``p_t``, else T."""
    p = _check_positions(p)
    if not lam > 0:
        raise ValueError(f"lambda must be > 0, got {lam}")
    n = p.shape[0]
    dist = np.linalg.norm(p[None, :, :] - p[:, None, :], axis=-1)  # (t, t'')
    later = np.triu(np.ones((n, n), dtype=bool), k=1)
    far = later & (dist >= lam)
    has = far.any(axis=1)
    first = np.argmax(far, axis=1)
    return np.where(has, first, n - 1)


def action_labels(p: np.ndarray, lam: float = LAMBDA_MM) -> tuple[np.ndarray, np.ndarray]:
    """Actions (N, 2) float32 of length ``lam`` (or 0) and the ``moving`` mask (N,) bool."""
    p = _check_positions(p)
    tp = target_indices(p, lam)
    delta = p[tp] - p
    norm = np.linalg.norm(delta, axis=1)
    moving = norm > ZERO_MM
    safe = np.where(moving, norm, 1.0)
    action = np.where(moving[:, None], lam * delta / safe[:, None], 0.0)
    return action.astype(np.float32), moving


def term_labels(p: np.ndarray, nu: float = NU_MM) -> np.ndarray:
    """Termination labels (N,) float32: 1 within ``nu`` of the final position, else 0."""
    p = _check_positions(p)
    if not nu >= 0:
        raise ValueError(f"nu must be >= 0, got {nu}")
    return (np.linalg.norm(p[-1] - p, axis=1) <= nu).astype(np.float32)


def extract(p: np.ndarray, lam: float = LAMBDA_MM, nu: float = NU_MM) -> Labels:
    """Both labels for one trajectory of positions ``p`` (N, 2) mm."""
    action, moving = action_labels(p, lam)
    return Labels(action=action, term=term_labels(p, nu), moving=moving)
