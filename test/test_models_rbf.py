"""RBF network and its associated Jacobian network (paper eqs. 15-15.4, 22-23)."""

from __future__ import annotations

import numpy as np
import pytest

from dfls_ros.models import MinMaxScaler, RBFModel
from dfls_ros.models.data import DataConfig, SyntheticEngine, generate_dataset

IN_LO = np.array([5.0, 0.0011, 150.0, 0.6])
IN_HI = np.array([90.0, 0.0055, 700.0, 1.4])
OUT_LO = np.array([5.0, 150.0, 0.6])
OUT_HI = np.array([60.0, 700.0, 1.4])


def random_rbf(rng: np.random.Generator, terms: str, n_c: int = 25) -> RBFModel:
    """An RBF net with random centres, radii and weights in physical scaling."""
    bias = rng.normal(0, 0.3, 3) if terms in ("bias", "linear") else None
    lin = rng.normal(0, 0.5, (3, 4)) if terms == "linear" else None
    return RBFModel(
        MinMaxScaler(IN_LO, IN_HI), MinMaxScaler(OUT_LO, OUT_HI),
        centres=rng.uniform(-1, 1, (n_c, 4)), radii=rng.uniform(0.4, 1.5, n_c),
        weights=rng.normal(0, 1.0, (3, n_c)), bias=bias, linear=lin,
    )


def points(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random inputs h across the envelope (physical units)."""
    return IN_LO + rng.uniform(0, 1, (n, 4)) * (IN_HI - IN_LO)


def central_fd(model: RBFModel, h: np.ndarray, rel_step: float = 1e-5) -> np.ndarray:
    """Central finite differences of predict, (3, 4), step rel_step x input range."""
    J = np.empty((3, 4))
    for i in range(4):
        d = rel_step * (IN_HI[i] - IN_LO[i])
        hp, hm = h.copy(), h.copy()
        hp[i] += d
        hm[i] -= d
        J[:, i] = (model.predict(hp) - model.predict(hm)) / (2 * d)
    return J


def dimensionless(J: np.ndarray) -> np.ndarray:
    """Jacobian in units of (output range)/(input range), so all entries are comparable."""
    return J * (IN_HI - IN_LO)[None, :] / (OUT_HI - OUT_LO)[:, None]


@pytest.fixture(scope="module")
def trained() -> RBFModel:
    ds = generate_dataset(SyntheticEngine, DataConfig(snr_db=20.0, n_test_traj=1, test_len=30))
    return RBFModel.fit(ds.z_train, ds.y_train, ds.in_scaler, ds.out_scaler, max_iter=10)


@pytest.mark.parametrize("terms", ["none", "bias", "linear"])
def test_jacobian_matches_central_differences(terms: str) -> None:
    rng = np.random.default_rng(11)
    model = random_rbf(rng, terms)
    for h in points(rng, 40):
        J = model.jacobian(h)
        fd = central_fd(model, h)
        np.testing.assert_allclose(dimensionless(J), dimensionless(fd), rtol=1e-6, atol=1e-8)


def test_trained_jacobian_matches_central_differences(trained: RBFModel) -> None:
    rng = np.random.default_rng(12)
    lo, hi = trained.in_scaler.lo, trained.in_scaler.hi
    for h in lo + rng.uniform(0, 1, (40, 4)) * (hi - lo):
        J = trained.jacobian(h)
        fd = np.empty((3, 4))
        for i in range(4):
            d = 1e-5 * (hi[i] - lo[i])
            hp, hm = h.copy(), h.copy()
            hp[i] += d
            hm[i] -= d
            fd[:, i] = (trained.predict(hp) - trained.predict(hm)) / (2 * d)
        scale = (hi - lo)[None, :] / trained.out_scaler.inv_scale[:, None]
        np.testing.assert_allclose(J * scale, fd * scale, rtol=1e-6, atol=1e-8)


def test_vectorised_and_fast_paths_agree() -> None:
    rng = np.random.default_rng(3)
    model = random_rbf(rng, "linear")
    H = points(rng, 50)
    P = model.predict(H)
    J = model.jacobian(H)
    assert P.shape == (50, 3) and J.shape == (50, 3, 4)
    for k in range(50):
        p1, j1 = model.predict_and_jacobian(H[k])
        np.testing.assert_allclose(p1, P[k], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(j1, J[k], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(model.predict(H[k]), P[k], rtol=1e-12)
        np.testing.assert_allclose(model.jacobian(H[k]), J[k], rtol=1e-12, atol=1e-15)


def test_eq15_pure_form() -> None:
    """With output_terms 'none' the normalised output is exactly LW phi (eq. 15)."""
    rng = np.random.default_rng(4)
    model = random_rbf(rng, "none")
    h = points(rng, 5)
    z = model.in_scaler.transform(h)
    phi = np.exp(-np.sum((z[:, None] - model.centres[None]) ** 2, axis=2) / model.radii**2)
    np.testing.assert_allclose(model.out_scaler.transform(model.predict(h)), phi @ model.weights.T,
                               rtol=1e-12, atol=1e-12)


def test_lpv_matrices_rows_and_columns() -> None:
    rng = np.random.default_rng(5)
    model = random_rbf(rng, "linear")
    for h in points(rng, 10):
        A, B, p = model.lpv_matrices(h)
        assert A.shape == (3, 3) and B.shape == (3, 2) and p.shape == (3,)
        J = model.jacobian(h)
        np.testing.assert_array_equal(A[:, 0], 0.0)            # Q_eng(t) not an input
        np.testing.assert_allclose(A[:, 1:], J[:, 2:], rtol=1e-12)   # d/d[n, lambda]
        np.testing.assert_allclose(B, J[:, :2], rtol=1e-12)          # d/d[TPS, m_fi]
        np.testing.assert_allclose(p, model.predict(h), rtol=1e-12)
    H = points(rng, 7)
    A, B, p = model.lpv_matrices(H)
    assert A.shape == (7, 3, 3) and B.shape == (7, 3, 2) and p.shape == (7, 3)
    np.testing.assert_array_equal(A[:, :, 0], 0.0)
    A0, B0, p0 = model.lpv_matrices(H[3])
    np.testing.assert_allclose(A[3], A0, rtol=1e-12)
    np.testing.assert_allclose(B[3], B0, rtol=1e-12)


def test_lpv_one_step_linearisation(trained: RBFModel) -> None:
    """p(h + dh) ~ p(h) + A dx + B du for a small perturbation (eqs. 17, 22-23)."""
    h = np.array([40.0, 0.003, trained.in_scaler.lo[2] * 0.5 + trained.in_scaler.hi[2] * 0.5,
                  1.0])
    A, B, p = trained.lpv_matrices(h)
    dh = np.array([0.5, 2e-5, 2.0, 0.005])
    pred = p + A @ np.array([0.0, dh[2], dh[3]]) + B @ dh[:2]
    exact = trained.predict(h + dh)
    assert np.all(np.abs(pred - exact) <= 0.02 * np.abs(exact - p) + 1e-3 * np.abs(p))


def test_input_shape_errors() -> None:
    model = random_rbf(np.random.default_rng(0), "none")
    with pytest.raises(ValueError):
        model.predict(np.zeros(3))
    with pytest.raises(ValueError):
        model.jacobian(np.zeros((2, 5)))
