"""Excitation, sample alignment, split and the SNR definition (dfls_ros/models/data.py)."""

from __future__ import annotations

import numpy as np

from dfls_ros.models.data import (
    DataConfig,
    SyntheticEngine,
    add_noise,
    aprbs,
    excitation,
    generate_dataset,
    make_pairs,
    simulate,
)


def test_aprbs_levels_and_holds() -> None:
    rng = np.random.default_rng(0)
    x = aprbs(rng, 2000, 5.0, 90.0, (3, 30))
    assert x.min() >= 5.0 and x.max() <= 90.0
    change = np.flatnonzero(np.diff(x) != 0) + 1
    runs = np.diff(np.concatenate([[0], change, [x.size]]))
    assert runs[:-1].min() >= 3 and runs.max() <= 30
    assert len(np.unique(x)) > 50


def test_excitation_respects_limits() -> None:
    cfg = DataConfig()
    for mode in ("independent", "lambda_band"):
        cfg.mode = mode
        u = excitation(np.random.default_rng(1), 500, cfg, SyntheticEngine())
        assert u.shape == (500, 2)
        assert u[:, 0].min() >= 5.0 and u[:, 0].max() <= 90.0
        assert u[:, 1].min() >= 0.0011 and u[:, 1].max() <= 0.0055


def test_pairs_are_one_step_ahead() -> None:
    plant = SyntheticEngine()
    u = excitation(np.random.default_rng(2), 100, DataConfig(), plant)
    sig = simulate(plant, u, 0.1)
    h, p = make_pairs(sig)
    assert h.shape == (100, 4) and p.shape == (100, 3)
    np.testing.assert_allclose(h[:, :2], u)                     # inputs applied over [t, t+1]
    np.testing.assert_allclose(p[:-1, 1:], h[1:, 2:])           # n, lambda at t+1 = next h
    # one explicit step from h[k] reproduces p[k]
    plant2 = SyntheticEngine()
    plant2.reset(u=tuple(u[0]))
    out = plant2.step(u=tuple(u[0]), dt=0.1)
    np.testing.assert_allclose([out.engine_torque, out.engine_speed, out.lambda_], p[0])


def test_snr_definition() -> None:
    rng = np.random.default_rng(4)
    y = np.column_stack([np.sin(np.linspace(0, 50, 20000)), 0.3 + 0.2 * rng.uniform(-1, 1, 20000)])
    for snr in (5.0, 20.0):
        yn, sigma = add_noise(y, snr, np.random.default_rng(5))
        p_sig = np.mean(y**2, axis=0)
        p_noise = np.mean((yn - y) ** 2, axis=0)
        np.testing.assert_allclose(10 * np.log10(p_sig / p_noise), snr, atol=0.1)
        np.testing.assert_allclose(sigma**2, p_sig / 10 ** (snr / 10))
    yn, sigma = add_noise(y, float("inf"), rng)
    np.testing.assert_array_equal(yn, y)


def test_dataset_split_scaling_and_seeds() -> None:
    cfg = DataConfig(seed=7, n_test_traj=2, test_len=60)
    ds = generate_dataset(SyntheticEngine, cfg)
    assert ds.h_train.shape == (950, 4) and ds.h_val.shape == (50, 4)
    assert ds.p_val.shape == (50, 3) and len(ds.h_test) == 2
    assert ds.h_test[0].shape == (80, 4) and ds.h_test_eval.shape == (120, 4)
    # clean inputs, noisy targets; both normalised with the saved scalers
    np.testing.assert_allclose(ds.z_train, ds.in_scaler.transform(ds.h_train))
    assert not np.allclose(ds.y_train, ds.out_scaler.transform(ds.p_train))
    allp = ds.out_scaler.transform(np.vstack([ds.p_train, ds.p_val]))
    assert allp.min() >= -1 - 1e-12 and allp.max() <= 1 + 1e-12
    # same seed -> same data; test set differs from training trajectory
    ds2 = generate_dataset(SyntheticEngine, cfg)
    np.testing.assert_array_equal(ds.y_train, ds2.y_train)
    np.testing.assert_array_equal(ds.h_test[1], ds2.h_test[1])
    assert not np.allclose(ds.h_test[0][:50], ds.h_train[:50])
    ds3 = generate_dataset(SyntheticEngine, DataConfig(seed=8, n_test_traj=1, test_len=10))
    assert not np.allclose(ds3.h_train, ds.h_train)
