"""Each network learns a synthetic nonlinear dynamic system (no plant needed)."""

from __future__ import annotations

import numpy as np
import pytest

from dfls_ros.models import ElmanModel, EngineModel, MLPModel, RBFModel, mape
from dfls_ros.models.data import DataConfig, SyntheticEngine, generate_dataset


@pytest.fixture(scope="module")
def clean():
    return generate_dataset(SyntheticEngine, DataConfig(seed=3, snr_db=float("inf")))


@pytest.fixture(scope="module")
def noisy():
    return generate_dataset(SyntheticEngine, DataConfig(seed=3, snr_db=5.0))


def persistence_mape(ds) -> np.ndarray:
    """MAPE of 'nothing changes' (n(t+1) = n(t), lambda(t+1) = lambda(t)) on the test set."""
    h, p = ds.h_test_eval, ds.p_test_eval
    return mape(p[:, 1:], h[:, 2:])


def elman_test_pred(m: ElmanModel, ds) -> np.ndarray:
    w = ds.config.test_warmup
    return np.vstack([m.predict(h)[w:] for h in ds.h_test])


def test_rbf_learns_clean(clean) -> None:
    m = RBFModel.fit(clean.z_train, clean.y_train, clean.in_scaler, clean.out_scaler)
    e = mape(clean.p_test_eval, m.predict(clean.h_test_eval))
    assert e[0] < 3.0 and e[1] < 0.2 and e[2] < 1.0, e
    assert np.all(e[1:] < 0.8 * persistence_mape(clean))


def test_rbf_pure_eq15_learns_clean(clean) -> None:
    m = RBFModel.fit(clean.z_train, clean.y_train, clean.in_scaler, clean.out_scaler,
                     output_terms="none")
    e = mape(clean.p_test_eval, m.predict(clean.h_test_eval))
    assert e[0] < 3.0 and e[1] < 0.5 and e[2] < 1.5, e
    assert np.all(m.bias == 0) and np.all(m.linear == 0)


def test_mlp_learns_clean(clean) -> None:
    m = MLPModel.fit(clean.z_train, clean.y_train, clean.in_scaler, clean.out_scaler)
    e = mape(clean.p_test_eval, m.predict(clean.h_test_eval))
    assert e[0] < 3.0 and e[1] < 0.2 and e[2] < 1.0, e


def test_mlp_paper_gd_reduces_error(clean) -> None:
    paper = dict(method="gd", prior="none", ridge=None)     # eq. (10) as the paper trains it
    m0 = MLPModel.fit(clean.z_train, clean.y_train, clean.in_scaler, clean.out_scaler,
                      max_epochs=1, **paper)
    m = MLPModel.fit(clean.z_train, clean.y_train, clean.in_scaler, clean.out_scaler,
                     lr=0.1, max_epochs=1000, **paper)
    assert np.all(m.linear == 0)
    e0 = mape(clean.p_test_eval, m0.predict(clean.h_test_eval))
    e = mape(clean.p_test_eval, m.predict(clean.h_test_eval))
    assert np.all(e < e0) and e[1] < 3.0, (e0, e)


def test_elman_learns_clean(clean) -> None:
    m = ElmanModel.fit(clean.z_train, clean.y_train, clean.in_scaler, clean.out_scaler)
    e = mape(clean.p_test_eval, elman_test_pred(m, clean))
    assert e[0] < 8.0 and e[1] < 1.0 and e[2] < 2.0, e


def test_elman_full_bptt_gradient_matches_fd() -> None:
    """One chunk = exact BPTT: the analytic gradient matches finite differences of the loss."""
    rng = np.random.default_rng(0)
    z = rng.uniform(-1, 1, (30, 4))
    y = np.tanh(z[:, :3] + 0.3 * np.roll(z[:, :3], 1, axis=0))
    from dfls_ros.models import elman as el

    grads = {}
    orig = el.Adam

    class Spy(orig):
        def step(self, theta, grad):
            grads.setdefault("theta", theta.copy())
            grads.setdefault("grad", grad.copy())
            return super().step(theta, grad)

    el.Adam = Spy
    try:
        s4 = el.MinMaxScaler(-np.ones(4), np.ones(4))
        s3 = el.MinMaxScaler(-np.ones(3), np.ones(3))
        fitted = el.ElmanModel.fit(z, y, s4, s3, n_hidden=5, max_epochs=1, n_chunks=1,
                                   val_fraction=0.0, ridge=None)
    finally:
        el.Adam = orig
    A0 = fitted.linear                  # persistence prior (default): fixed, not trained
    assert A0[1, 2] == 1.0 and A0[2, 3] == 1.0 and np.count_nonzero(A0) == 2
    theta, grad = grads["theta"], grads["grad"]
    H = 5
    sizes = np.cumsum([H * 4, H * H, H, 3 * H, 3])[:-1]

    def loss(th):
        iw, lw1, b1, lw2, b2 = np.split(th, sizes)
        m = el.ElmanModel(s4, s3, iw.reshape(H, 4), lw1.reshape(H, H), b1, lw2.reshape(3, H), b2,
                          linear=A0)
        e = m._run(z, np.zeros(H))[1] - y
        return np.mean(e * e)

    fd = np.array([(loss(theta + d) - loss(theta - d)) / 2e-6
                   for d in np.eye(theta.size) * 1e-6])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9)


def test_elman_sequence_state_is_carried(clean) -> None:
    m = ElmanModel.fit(clean.z_train[:200], clean.y_train[:200], clean.in_scaler,
                       clean.out_scaler, max_epochs=20)
    h = clean.h_test[0][:40]
    full = m.predict(h)
    first, ctx = m.predict(h[:25], return_context=True)
    second = m.predict(h[25:], context=ctx)
    np.testing.assert_allclose(np.vstack([first, second]), full, rtol=1e-12)
    m.reset_state()
    stepped = np.array([m.step(x) for x in h])
    np.testing.assert_allclose(stepped, full, rtol=1e-10)
    assert not np.allclose(m.predict(h[25:]), full[25:])     # zero context differs


@pytest.fixture(scope="module")
def noisy20():
    return generate_dataset(SyntheticEngine, DataConfig(seed=3, snr_db=20.0))


def test_networks_track_at_20db(noisy20) -> None:
    """With 20 dB noise on the targets the nets stay close to the truth: torque within 3 % of
    its range on average (measured RBF 1.4 %, MLP 0.9 %); the RBF (persistence prior) also
    predicts the speed at under 0.7x the 'no change' error (measured 0.49x)."""
    ds = noisy20
    base = persistence_mape(ds)
    span = ds.out_scaler.hi - ds.out_scaler.lo
    r = RBFModel.fit(ds.z_train, ds.y_train, ds.in_scaler, ds.out_scaler)
    m = MLPModel.fit(ds.z_train, ds.y_train, ds.in_scaler, ds.out_scaler)
    for name, pred in (("rbf", r.predict(ds.h_test_eval)), ("mlp", m.predict(ds.h_test_eval))):
        nmae = np.mean(np.abs(pred - ds.p_test_eval), axis=0) / span
        assert nmae[0] < 0.03, (name, nmae)
    err = mape(ds.p_test_eval, r.predict(ds.h_test_eval))
    assert err[1] < 0.7 * base[0], (err, base)


def test_rbf_prior_helps_at_5db(noisy) -> None:
    """At the paper's 5 dB the persistence prior + GCV ridge beats the pure eq. (15) net by far
    on the speed (measured 0.27 % vs 2.08 %). Against 'no change' see
    test_learned_speed_beats_persistence."""
    r = RBFModel.fit(noisy.z_train, noisy.y_train, noisy.in_scaler, noisy.out_scaler)
    r0 = RBFModel.fit(noisy.z_train, noisy.y_train, noisy.in_scaler, noisy.out_scaler,
                      output_terms="none")
    e = mape(noisy.p_test_eval, r.predict(noisy.h_test_eval))
    e0 = mape(noisy.p_test_eval, r0.predict(noisy.h_test_eval))
    assert e[1] < 0.25 * e0[1], (e, e0)


def _fit_predict(kind: str, ds) -> tuple[np.ndarray, np.ndarray]:
    """(true, predicted) test-set outputs of a freshly trained network of ``kind``."""
    cls = {"rbf": RBFModel, "mlp": MLPModel, "elman": ElmanModel}[kind]
    m = cls.fit(ds.z_train, ds.y_train, ds.in_scaler, ds.out_scaler)
    pred = elman_test_pred(m, ds) if kind == "elman" else m.predict(ds.h_test_eval)
    return ds.p_test_eval, pred


#: Upper bounds of the speed-MAPE ratio to 'no change', per (network, data); measured on these
#: data (seed 3) in brackets. Clean and 20 dB: a real margin. 5 dB (the paper's SNR): the
#: noise std on the speed targets is ~0.38 of the half range (~95 rad/s per sample) against a
#: one-step change of a few rad/s; even the best linear correction to persistence fitted by
#: least squares scores 1.36x, and the most a learned model can do is to shrink its correction
#: almost to zero: the GCV ridge does (21.5 for the speed), 0.984 (0.95 .. 1.000 over data seeds
#: 0-5: at 1.000 it is persistence itself).
SPEED_RATIO_BOUND: dict[tuple[str, str], float] = {
    ("rbf", "clean"): 0.3,      # 0.12
    ("mlp", "clean"): 0.3,      # 0.067
    ("elman", "clean"): 0.3,    # 0.12
    ("rbf", "20db"): 0.7,       # 0.49
    ("mlp", "20db"): 0.8,       # 0.54
    ("elman", "20db"): 0.7,     # 0.46
    ("rbf", "5db"): 0.99,       # 0.984
}


@pytest.mark.parametrize(("kind", "snr"), list(SPEED_RATIO_BOUND))
def test_learned_speed_beats_persistence(kind, snr, request) -> None:
    """A learned model must predict n(t+1) better than n(t+1) = n(t) (the 'no change'
    prediction, test MAPE 0.27 % here), by the margin of ``SPEED_RATIO_BOUND``.

    What makes it (issue 10): every network learns the correction to the persistence prior
    (RBF: in its linear term; MLP, Elman: a fixed linear term), the output layer's ridge is
    chosen per output (RBF: GCV over 0, 1e-9 .. 1e3; MLP, Elman: on the held-out samples), so a
    noise-dominated speed row is shrunk towards 'no change'. Before: 20 dB MLP 1.19x (no prior),
    5 dB RBF 1.14x (GCV grid ending at 1.0, chosen for the speed)."""
    ds = request.getfixturevalue({"clean": "clean", "20db": "noisy20", "5db": "noisy"}[snr])
    p, pred = _fit_predict(kind, ds)
    ratio = mape(p, pred)[1] / persistence_mape(ds)[0]
    bound = SPEED_RATIO_BOUND[(kind, snr)]
    assert ratio < bound, f"{kind} at {snr}: speed MAPE {ratio:.3f}x the 'no change' prediction"


def test_prior_is_an_exact_linear_term(clean) -> None:
    """MLP and Elman with the prior: the fixed linear term is the 'no change' map, so a network
    whose nonlinear part outputs zero predicts n(t+1) = n(t), lambda(t+1) = lambda(t)."""
    from dfls_ros.models.base import persistence_prior

    A0, c0 = persistence_prior(clean.in_scaler, clean.out_scaler)
    h = clean.h_test_eval[:50]
    for cls in (MLPModel, ElmanModel):
        m = cls.fit(clean.z_train[:200], clean.y_train[:200], clean.in_scaler,
                    clean.out_scaler, max_epochs=2)
        np.testing.assert_array_equal(m.linear, A0)
        arr = {k[6:]: v for k, v in m.arrays().items() if k.startswith("param_")}
        for k in arr:
            if k.startswith("lw"):
                arr[k] = np.zeros_like(arr[k])
        arr["b2"] = c0
        zero = cls.__new__(cls)
        EngineModel.__init__(zero, m.in_scaler, m.out_scaler, {})
        zero._set_param_arrays(arr)
        np.testing.assert_allclose(zero.predict(h)[:, 1:], h[:, 2:], rtol=1e-12)


def test_training_is_deterministic(clean) -> None:
    """Bit for bit, but only within one process (same BLAS kernels, same SIMD paths)."""
    a = RBFModel.fit(clean.z_train, clean.y_train, clean.in_scaler, clean.out_scaler, seed=5)
    b = RBFModel.fit(clean.z_train, clean.y_train, clean.in_scaler, clean.out_scaler, seed=5)
    for k, v in a.arrays().items():
        np.testing.assert_array_equal(b.arrays()[k], v)
