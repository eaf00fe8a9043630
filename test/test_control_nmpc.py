"""NMPC peer (benchmark only): skipped without CasADi; one closed-loop second on the real
plant when the trained model is present. (The BLAS thread limit with CasADi's OpenBLAS loaded
is checked in test_blas_threads.py, which also runs without CasADi, against scipy's.)"""

from __future__ import annotations

import numpy as np
import pytest

from dfls_ros.paths import config_dir

casadi = pytest.importorskip("casadi")
MODEL = config_dir() / "models" / "rbf_engine.npz"


@pytest.mark.skipif(not MODEL.is_file(), reason="trained RBF model not present")
def test_nmpc_runs_and_matches_the_rbf_forward_map():
    from dfls_ros.control.nmpc import _rbf_casadi, build_nmpc
    from dfls_ros.models.rbf import RBFModel
    from dfls_ros.sim import run_closed_loop

    model = RBFModel.load(MODEL)
    f = _rbf_casadi(casadi, model)
    rng = np.random.default_rng(0)
    for _ in range(5):
        h = np.array([rng.uniform(15, 80), rng.uniform(0.0015, 0.005), rng.uniform(250, 600),
                      rng.uniform(0.8, 1.2)])
        np.testing.assert_allclose(np.asarray(f(h)).ravel(), model.predict(h), rtol=1e-10)
    ctl = build_nmpc(engine_model=model)
    r = run_closed_loop("hover_hold", "nmpc", 0, duration=4.0, engine_model=model,
                        controller_obj=ctl)
    assert np.all(np.isfinite(r.inputs)) and r.metrics["fallbacks"] == 0
    assert abs(r.metrics["thrust_rel_err_pct"]["max"]) < 3.0

