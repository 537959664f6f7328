"""Property tests for the paper's supervision extraction (train/labels.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from collect.operators import SupervisorConfig
from sim2d.geometry import PLACE_TOL_MM
from train.labels import LAMBDA_MM, NU_MM, action_labels, extract, target_indices, term_labels

coords = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False, width=32)
# Positions on a coarse grid make repeated points and exact-lambda distances likely.
grid_coords = st.integers(min_value=-8, max_value=8).map(lambda i: i * 0.25)


def trajectories(elements: st.SearchStrategy[float] = coords, max_len: int = 12):
    return st.integers(min_value=1, max_value=max_len).flatmap(
        lambda n: arrays(np.float64, (n, 2), elements=elements)
    )


def _reference_target(p: np.ndarray, t: int, lam: float) -> int:
    """The paper's t' written as literally as possible."""
    cand = [u for u in range(t + 1, len(p)) if np.linalg.norm(p[u] - p[t]) >= lam]
    return min(cand + [len(p) - 1])


@settings(max_examples=150, deadline=None)
@given(st.one_of(trajectories(), trajectories(grid_coords)))
def test_actions_follow_the_paper(p: np.ndarray) -> None:
    lab = extract(p)
    n = len(p)
    assert lab.action.shape == (n, 2) and lab.action.dtype == np.float32
    assert lab.term.shape == (n,) and lab.moving.shape == (n,)
    tp = target_indices(p)
    for t in range(n):
        assert tp[t] == _reference_target(p, t, LAMBDA_MM)
        delta = p[tp[t]] - p[t]
        norm = np.linalg.norm(delta)
        if lab.moving[t]:
            # Length lambda, pointing at p_t'.
            assert np.linalg.norm(lab.action[t]) == pytest.approx(LAMBDA_MM, abs=1e-5)
            assert np.allclose(lab.action[t], LAMBDA_MM * delta / norm, atol=1e-5)
        else:
            # Zero action only where p_t' = p_t, which forces t' = T and phi_t = 1.
            assert np.all(lab.action[t] == 0)
            assert tp[t] == n - 1 and norm <= 1e-6
            assert lab.term[t] == 1


@settings(max_examples=150, deadline=None)
@given(trajectories())
def test_termination_is_distance_to_final(p: np.ndarray) -> None:
    phi = term_labels(p)
    d = np.linalg.norm(p[-1] - p, axis=1)
    assert np.array_equal(phi == 1, d <= NU_MM)
    assert phi[-1] == 1  # the final waypoint is always terminal


@given(st.integers(1, 10), coords, coords)
def test_never_moving_trajectory(n: int, x: float, y: float) -> None:
    p = np.tile([x, y], (n, 1))
    lab = extract(p)
    assert np.all(lab.action == 0) and not lab.moving.any()
    assert np.all(lab.term == 1)


def test_short_moves_point_at_last_waypoint() -> None:
    # Never moves lambda: every action points at the last waypoint, with length lambda.
    p = np.array([[0.0, 0.0], [0.2, 0.0], [0.4, 0.0], [0.5, 0.0]])
    a, moving = action_labels(p)
    assert np.allclose(a[:3], [[1, 0]] * 3) and moving[:3].all()
    assert np.all(a[3] == 0) and not moving[3]


def test_first_far_waypoint_is_chosen() -> None:
    # t=0: p1 is 0.5 away, p2 is exactly lambda away -> t'=2 (>= lambda), not p3.
    p = np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 1.0], [3.0, 0.0]])
    assert target_indices(p)[0] == 2
    a, _ = action_labels(p)
    assert np.allclose(a[0], [0.0, 1.0])


def test_return_to_start_is_zero_action() -> None:
    # Moves away and comes back to where it started: at t=0, t'=1 (far), so a real action;
    # at the last waypoint the action is zero.
    p = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 0.0]])
    a, moving = action_labels(p)
    assert np.allclose(a[0], [1.0, 0.0]) and np.allclose(a[1], [-1.0, 0.0])
    assert moving.tolist() == [True, True, False]


def test_paper_example_termination_fraction() -> None:
    # A straight 5 mm approach sampled every 0.5 mm: with the paper's nu = 2 mm the last five
    # points are terminal, with the default 1.25 mm the last three.
    p = np.stack([np.linspace(5, 0, 11), np.zeros(11)], axis=1)
    assert term_labels(p, nu=2.0).tolist() == [0] * 6 + [1] * 5
    assert NU_MM == 1.25 and term_labels(p).tolist() == [0] * 8 + [1] * 3


def test_default_nu_labels_done_only_where_a_drop_seats() -> None:
    # A scripted place demonstration ends once the block looks within the supervisor's place
    # end tolerance of the peg; a frame within nu of that end is then at most their sum off the
    # peg, which must be inside the distance a drop seats within (else "done" is taught where a
    # drop misses, the failure the default nu exists to avoid).
    farthest_end = max(SupervisorConfig().place_end_tol_mm)
    assert NU_MM + farthest_end <= PLACE_TOL_MM
    assert 2.0 + farthest_end > PLACE_TOL_MM  # the paper's nu would not be


@pytest.mark.parametrize("bad", [np.zeros((0, 2)), np.zeros((3,)), np.array([[np.nan, 0.0]])])
def test_rejects_bad_input(bad: np.ndarray) -> None:
    with pytest.raises(ValueError):
        extract(bad)
