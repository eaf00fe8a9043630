"""NMPC peer (benchmark only): skipped without CasADi; one closed-loop second on the real
plant when the trained model is present."""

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


def test_blas_thread_limit_reaches_numpys_openblas_with_casadis_loaded(monkeypatch):
    """IPOPT brings CasADi's own OpenBLAS into the process; the trainers' single-thread BLAS
    limit (bit-reproducible training) must still land on the one numpy uses."""
    import ctypes

    from dfls_ros.models import _optim

    x = casadi.SX.sym("x")
    casadi.nlpsol("s", "ipopt", {"x": x, "f": (x - 1) ** 2},
                  {"print_time": False, "ipopt.print_level": 0})(x0=0)
    with open("/proc/self/maps") as fh:
        numpy_blas = [ln.split()[-1] for ln in fh if "numpy.libs" in ln and "openblas" in ln]
    if not numpy_blas:
        pytest.skip("numpy is not using its bundled OpenBLAS here")
    numpy_threads = ctypes.CDLL(numpy_blas[0]).scipy_openblas_get_num_threads64_
    monkeypatch.setattr(_optim, "_BLAS_FUNCS", None)
    with _optim.blas_threads(1):
        assert numpy_threads() == 1
