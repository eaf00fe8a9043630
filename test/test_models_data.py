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


def test_ramps_excitation_band_rate_and_seed() -> None:
    """Mode 'ramps': equilibria in the TPS band, rate-limited ramps, deterministic per seed."""
    cfg = DataConfig(mode="ramps", tps_band=(10.0, 40.0), lambda_band=(0.8, 1.1),
                     ramp_rate=8.0, dither=(0.0, 0.0), p_dither=0.0)
    u = excitation(np.random.default_rng(3), 1500, cfg, SyntheticEngine())
    assert u.shape == (1500, 2)
    assert u[:, 0].min() >= 10.0 - 1e-9 and u[:, 0].max() <= 40.0 + 1e-9
    assert u[:, 0].min() < 12.0 and u[:, 0].max() > 38.0          # the band is swept
    assert u[:, 1].min() >= 0.0011 and u[:, 1].max() <= 0.0055
    assert np.abs(np.diff(u[:, 0])).max() <= 8.0 * cfg.dt + 1e-9   # no jumps: ramps
    assert np.mean(np.diff(u[:, 0]) == 0.0) > 0.2                  # and holds
    u2 = excitation(np.random.default_rng(3), 1500, cfg, SyntheticEngine())
    np.testing.assert_array_equal(u, u2)
    # with the dither: multiplicative, within its amplitude around the ramp
    cfg_d = DataConfig(mode="ramps", tps_band=(10.0, 40.0), dither=(0.2, 0.1), p_dither=1.0)
    ud = excitation(np.random.default_rng(3), 500, cfg_d, SyntheticEngine())
    assert ud[:, 0].min() >= 8.0 - 1e-9 and ud[:, 0].max() <= 48.0 + 1e-9
    assert np.abs(np.diff(ud[:, 0])).max() > 8.0 * cfg_d.dt        # the dither steps


def test_measured_noise_is_one_reading_per_sample() -> None:
    """noise_on='measured': commands exact; n, lambda of h(k+1) = those of p(k) (one sensor
    reading), std noise_std on the normalised scale, torque noisy too."""
    cfg = DataConfig(seed=2, mode="ramps", n_samples=3000, n_train=2900, noise_on="measured",
                     noise_std=0.01, n_test_traj=1, test_len=10)
    ds = generate_dataset(SyntheticEngine, cfg)
    clean_z = ds.in_scaler.transform(ds.h_train)
    clean_y = ds.out_scaler.transform(ds.p_train)
    np.testing.assert_array_equal(ds.z_train[:, :2], clean_z[:, :2])      # TPS, fuel exact
    h_noisy = ds.in_scaler.inverse(ds.z_train)
    p_noisy = ds.out_scaler.inverse(ds.y_train)
    np.testing.assert_allclose(h_noisy[1:, 2:], p_noisy[:-1, 1:], rtol=1e-12, atol=1e-9)
    e = ds.y_train - clean_y
    np.testing.assert_allclose(e.std(axis=0), 0.01, rtol=0.06)
    assert abs(float(np.mean(e))) < 0.002
    assert ds.noise_sigma == {"measured": [0.01, 0.01, 0.01]}
    # same setting at a fixed std on the targets only: iid, the inputs clean
    cfg2 = DataConfig(seed=2, n_test_traj=1, test_len=10, noise_on="outputs", noise_std=0.02)
    ds2 = generate_dataset(SyntheticEngine, cfg2)
    np.testing.assert_array_equal(ds2.z_train, ds2.in_scaler.transform(ds2.h_train))
    assert ds2.noise_sigma == {"outputs": [0.02, 0.02, 0.02]}


def test_paper_noise_unchanged_by_the_noise_refactoring() -> None:
    """The Table-2 setting (5 dB SNR on the targets) draws exactly as before: rng([seed, 5])."""
    from dfls_ros.models.data import add_noise

    cfg = DataConfig(seed=4, n_test_traj=1, test_len=10)
    ds = generate_dataset(SyntheticEngine, cfg)
    y, _ = add_noise(ds.out_scaler.transform(ds.p_train), 5.0, np.random.default_rng([4, 5]))
    np.testing.assert_array_equal(ds.y_train, y)
