"""NMPC peer (benchmark only): skipped without CasADi; one closed-loop second on the real
plant when the trained model is present. (The BLAS thread limit with CasADi's OpenBLAS loaded
is checked in test_blas_threads.py, which also runs without CasADi, against scipy's.)"""

from __future__ import annotations

import numpy as np
import pytest

from dfls_ros.paths import config_dir

casadi = pytest.importorskip("casadi")
MODEL = config_dir() / "models" / "rbf_engine.npz"


@pytest.fixture(scope="module")
def peer():
    """(model, reference NMPC), built once (an NLP takes seconds to set up)."""
    if not MODEL.is_file():
        pytest.skip("trained RBF model not present")
    from dfls_ros.control.nmpc import build_nmpc
    from dfls_ros.models.rbf import RBFModel

    model = RBFModel.load(MODEL)
    return model, build_nmpc(engine_model=model)


def test_nmpc_runs_and_matches_the_rbf_forward_map(peer):
    from dfls_ros.control.nmpc import _rbf_casadi
    from dfls_ros.sim import run_closed_loop

    model, ctl = peer
    f = _rbf_casadi(casadi, model)
    rng = np.random.default_rng(0)
    for _ in range(5):
        h = np.array([rng.uniform(15, 80), rng.uniform(0.0015, 0.005), rng.uniform(250, 600),
                      rng.uniform(0.8, 1.2)])
        np.testing.assert_allclose(np.asarray(f(h)).ravel(), model.predict(h), rtol=1e-10)
    r = run_closed_loop("hover_hold", "nmpc", 0, duration=4.0, engine_model=model,
                        controller_obj=ctl)
    assert np.all(np.isfinite(r.inputs)) and r.metrics["fallbacks"] == 0
    assert abs(r.metrics["thrust_rel_err_pct"]["max"]) < 3.0



def test_fair_peer_solves_the_same_problem_at_the_osqp_tolerance(peer):
    """The speed peer (issue 13): IPOPT at OSQP's tolerance with warm-started multipliers gives
    the reference peer's commands (to the tolerance's effect) in fewer iterations. Without the
    JIT here (compiling takes tens of seconds; the benchmark compiles), on a short horizon
    (N2 3, Nc 2) so that the two NLPs build quickly."""
    from dfls_ros.control.ampc import load_ampc_config
    from dfls_ros.control.baselines import variant_config
    from dfls_ros.control.nmpc import build_nmpc
    from dfls_ros.sim import run_closed_loop

    model, _ = peer
    cfg = variant_config(load_ampc_config(), {"mpc": {"n2": 3, "nc": 2}})
    ref = build_nmpc(cfg, engine_model=model)
    fair = build_nmpc(cfg, engine_model=model, peer="fair", jit=False)
    assert fair.peer == "fair" and not fair.compiled and ref.peer == "reference"
    runs = [run_closed_loop("takeoff_preparation", "nmpc", 0, duration=1.0, engine_model=model,
                            controller_obj=c, ampc_config=cfg) for c in (ref, fair)]
    for r in runs:
        assert r.metrics["fallbacks"] == 0 and np.all(np.isfinite(r.inputs))
    # measured: TPS within 0.05 %, fuel within 2e-7 kg/s of the 1e-8 solution
    np.testing.assert_allclose(runs[1].inputs[:, 0], runs[0].inputs[:, 0], atol=0.2)
    np.testing.assert_allclose(runs[1].inputs[:, 1], runs[0].inputs[:, 1], atol=2e-6)
    assert fair.stats["iterations"] < ref.stats["iterations"]
    with pytest.raises(ValueError, match="peer"):
        build_nmpc(engine_model=model, peer="fast")
