"""dfls-sim: the closed loop on the real plant with the trained RBF model (the paper's
take-off profile must meet the issue's error bounds), the CLI, overrides and disturbances."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dfls_ros.paths import config_dir
from dfls_ros.sim import main, run_closed_loop

MODEL = config_dir() / "models" / "rbf_engine.npz"
needs_model = pytest.mark.skipif(not MODEL.is_file(),
                                 reason=f"trained RBF model {MODEL} not present")


@pytest.fixture(scope="module")
def rbf():
    from dfls_ros.models.rbf import RBFModel

    return RBFModel.load(MODEL)


@needs_model
@pytest.mark.parametrize("seed", [0, 1])
def test_paper_profile_closed_loop(rbf, seed):
    """What the AMPC achieves now on the paper's take-off profile (docs/control_report.md):
    thrust -2.2 .. +5.6 %, AFR -0.9 .. +3.7 % over 10 seeds; no divergence, fallback or limit
    violation. Bounds with a small margin, to catch regressions."""
    r = run_closed_loop("takeoff_preparation", "ampc", seed, engine_model=rbf)
    m = r.metrics
    assert not m["diverged"]
    assert -3.0 <= m["thrust_rel_err_pct"]["min"] and m["thrust_rel_err_pct"]["max"] <= 6.5
    assert -1.5 <= m["afr_rel_err_pct"]["min"] and m["afr_rel_err_pct"]["max"] <= 4.5
    assert m["thrust_rmse_kgf"] < 0.6 and m["afr_rmse"] < 0.009
    assert m["fallbacks"] == 0
    assert m["constraint_violation_max"] == 0.0
    assert np.all(np.isfinite(r.inputs))


@needs_model
def test_paper_profile_meets_issue_targets(rbf):
    m = run_closed_loop("takeoff_preparation", "ampc", 0, engine_model=rbf).metrics
    assert -2.0 <= m["thrust_rel_err_pct"]["min"] and m["thrust_rel_err_pct"]["max"] <= 2.0
    assert -1.5 <= m["afr_rel_err_pct"]["min"] and m["afr_rel_err_pct"]["max"] <= 1.5


@needs_model
def test_linear_mpc_is_worse_than_ampc(rbf):
    """The paper's comparison: the model frozen at idle diverges while the thrust ramps."""
    lin = run_closed_loop("takeoff_preparation", "linear-mpc", 0, engine_model=rbf)
    lin_paper = run_closed_loop("takeoff_preparation", "linear-mpc-paper", 0, engine_model=rbf)
    ampc = run_closed_loop("takeoff_preparation", "ampc", 0, engine_model=rbf)
    assert lin.metrics["diverged"] and lin_paper.metrics["diverged"]
    assert lin.metrics["thrust_rmse_kgf"] > 10.0 * ampc.metrics["thrust_rmse_kgf"]


@needs_model
def test_hover_disturbance_removed_by_estimator(rbf):
    on = run_closed_loop("hover_hold", "ampc", 0, engine_model=rbf)
    off = run_closed_loop("hover_hold", "ampc-noest", 0, engine_model=rbf)
    sel = (on.t > 14.0) & (on.t < 20.0)  # 6 s into the -4 kgf load
    err_on = np.mean(on.output[sel, 0] - on.reference[sel, 0]) / 9.80665
    err_off = np.mean(off.output[sel, 0] - off.reference[sel, 0]) / 9.80665
    assert abs(err_on) < 0.3
    assert err_off < -2.0


@needs_model
def test_cli_json_and_plant_override(tmp_path, rbf):
    over = tmp_path / "mismatch.yaml"
    over.write_text("combustion:\n  eta_max: 0.40\n")
    out = tmp_path / "m.json"
    png = tmp_path / "run.png"
    rc = main(["--profile", "takeoff_preparation", "--controller", "ampc", "--seed", "3",
               "--duration", "6", "--json", str(out), "--plant-params", str(over),
               "--plot", str(png)])
    assert rc == 0
    m = json.loads(out.read_text())
    for key in ("thrust_rel_err_pct", "afr_rel_err_pct", "thrust_rmse_kgf", "afr_rmse",
                "diverged", "step_ms", "fallbacks", "constraint_violation_max"):
        assert key in m
    assert set(m["step_ms"]) == {"p50", "p99", "max"}
    assert m["duration_s"] == 6.0 and not m["diverged"]
    assert png.stat().st_size > 10_000


def test_cli_rejects_unknown_profile(capsys):
    assert main(["--profile", "no_such_profile", "--json", "-"]) == 2
    assert "no_such_profile" in capsys.readouterr().err
