"""Condensed QP of eq. (16): prediction vs simulation, unconstrained optimum vs the analytic
solution, hard input and soft output limits."""

from __future__ import annotations

import numpy as np
import pytest

from dfls_ros.control.qp import AffineModel, CondensedQP, MPCSettings, prediction_matrices
from dfls_ros.units import KGF


def _model(seed: int = 0) -> AffineModel:
    rng = np.random.default_rng(seed)
    A = np.array([[0.0, -0.1, 20.0], [0.0, 0.95, 5.0], [0.0, 1e-4, 0.4]])
    A *= 1.0 + 0.1 * rng.standard_normal((3, 3))
    B = np.array([[0.3, 15000.0], [0.5, 3000.0], [0.008, -200.0]])
    C = np.array([[6.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    c = np.array([0.2, 1.0, 0.001])
    y1 = np.array([60 * KGF, 0.95])
    return AffineModel(A, B, C, c, y1, np.array([40.0, 0.003]))


def _simulate(m: AffineModel, du: np.ndarray, n2: int) -> np.ndarray:
    """Outputs y_1..y_n2 of the affine model for input moves du (nc, 2), by plain simulation."""
    dx = np.zeros(3)
    du_cum = np.zeros(2)
    ys = []
    for j in range(n2):
        if j < du.shape[0]:
            du_cum = du_cum + du[j]
        dx = m.A @ dx + m.B @ du_cum + m.c
        ys.append(m.y1 + m.C @ (dx - m.c))
    return np.array(ys)


def test_prediction_matches_simulation():
    m = _model()
    s = MPCSettings()
    qp = CondensedQP(s)
    du = np.array([[1.0, 1e-4], [-0.5, 2e-5], [0.2, -1e-5]])
    csb, free = prediction_matrices(m.A, m.B, m.C, m.c, s.n2, s.nc)
    G = csb[qp._gidx].transpose(0, 2, 1, 3).reshape(-1, 6)
    y = (m.y1 + free).reshape(-1) + G @ du.reshape(-1)
    np.testing.assert_allclose(y.reshape(s.n2, 2), _simulate(m, du, s.n2), rtol=1e-12)


def test_unconstrained_optimum_matches_analytic():
    """With no limit active the QP optimum is the least-squares solution of eq. (16)."""
    m = _model(1)
    s = MPCSettings(eps_abs=1e-9, eps_rel=1e-9, max_iter=20000, polishing=True)
    qp = CondensedQP(s)
    free_y = _simulate(m, np.zeros((3, 2)), s.n2)
    ref = free_y + np.array([2.0 * KGF, 0.01])  # a small, reachable change
    res = qp.solve(m, ref)
    assert res.ok
    # analytic oracle, built column by column from simulations (independent of the condensing)
    ku = 2.0 / np.array([85.0, 0.0044])
    ky = 2.0 / np.array([150.0 * KGF, 0.58])
    cols = []
    for i in range(6):
        e = np.zeros(6)
        e[i] = 1.0 / ku[i % 2]  # one scaled unit of move i
        cols.append(((_simulate(m, e.reshape(3, 2), s.n2) - free_y) * ky).reshape(-1))
    G = np.array(cols).T
    r = ((ref - free_y) * ky).reshape(-1)
    H = s.epsilon * G.T @ G + s.xi * np.eye(6)
    z = np.linalg.solve(H, s.epsilon * G.T @ r)
    np.testing.assert_allclose(res.du.reshape(-1) * np.tile(ku, 3), z, atol=1e-6)
    np.testing.assert_allclose(res.y_pred, _simulate(m, res.du, s.n2), rtol=1e-9)
    assert np.all(res.slack < 1e-6)


def test_hard_input_limits_hold():
    m = _model(2)
    qp = CondensedQP(MPCSettings())
    ref = np.tile([140 * KGF, 1.0], (8, 1))  # asks for far more than the inputs allow
    res = qp.solve(m, ref)
    assert res.ok
    tol = 1e-4 * np.array([85, 0.0044])  # eps_abs 1e-4 on the scaled QP (no polishing)
    assert np.all(res.u_plan >= np.array([5.0, 0.0011]) - tol)
    assert np.all(res.u_plan <= np.array([90.0, 0.0055]) + tol)
    assert res.u_plan[-1, 0] > 89.9  # the limit is active
    exact = CondensedQP(MPCSettings(polishing=True)).solve(m, ref)  # polished: exact active set
    assert np.all(exact.u_plan <= np.array([90.0, 0.0055]) + 1e-9)
    ref = np.tile([0.0, 1.0], (8, 1))
    res = qp.solve(m, ref)
    assert res.ok and np.all(res.u_plan >= np.array([5.0, 0.0011]) - 1e-5)


def test_soft_output_limit_is_respected_and_always_feasible():
    m = _model(3)
    s = MPCSettings()
    qp = CondensedQP(s)
    free_y = _simulate(m, np.zeros((3, 2)), s.n2)
    # reference above the 1.26 lambda limit: the optimum stops at the limit (soft, tiny slack)
    ref = np.column_stack((free_y[:, 0], np.full(8, 1.40)))
    res = qp.solve(m, ref)
    assert res.ok
    assert res.y_pred[:, 1].max() <= 1.26 + 0.005
    free = CondensedQP(MPCSettings(y_max=(150 * KGF, 5.0))).solve(m, ref)
    assert free.y_pred[:, 1].max() > 1.27  # without the limit it would have gone above it
    # a start outside the limits is still feasible (slack), never an infeasible QP
    m2 = AffineModel(m.A, m.B, m.C, m.c, np.array([160 * KGF, 1.3]), m.u_prev)
    res2 = qp.solve(m2, np.tile([80 * KGF, 1.0], (8, 1)))
    assert res2.ok and np.all(res2.slack >= -1e-6)


def test_settings_validation():
    with pytest.raises(ValueError, match="nc"):
        MPCSettings(nc=0).validate()
    with pytest.raises(ValueError, match="unknown"):
        MPCSettings.from_dict({"horizon": 8})
    s = MPCSettings.from_dict({"n2": 10, "u_min": [6.0, 0.0012]})
    assert s.n2 == 10 and s.u_min == (6.0, 0.0012)


@pytest.mark.parametrize("tail", ["ramp", ("ramp", "hold"), ("hold", "ramp")])
def test_ramp_tail_prediction_matches_simulation(tail):
    """tail 'ramp': after Nc the input keeps changing by the last move each sample."""
    m = _model(4)
    s = MPCSettings(tail=tail, eps_abs=1e-9, eps_rel=1e-9, max_iter=20000)
    qp = CondensedQP(s)
    free_y = _simulate(m, np.zeros((3, 2)), s.n2)
    res = qp.solve(m, free_y + np.array([3.0 * KGF, 0.01]))
    assert res.ok and res.u_plan.shape == (s.n2, 2)
    du = res.du
    tails = (tail, tail) if isinstance(tail, str) else tail
    tail_moves = np.repeat(du[-1:], s.n2 - s.nc, axis=0)
    tail_moves[:, [t == "hold" for t in tails]] = 0.0
    moves = np.vstack((du, tail_moves))
    np.testing.assert_allclose(res.y_pred, _simulate(m, moves, s.n2), rtol=1e-9)
    np.testing.assert_allclose(res.u_plan, m.u_prev + np.cumsum(moves, axis=0), rtol=1e-12)
