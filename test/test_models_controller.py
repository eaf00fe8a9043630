"""The controller's RBF (config/models/rbf_engine.npz) against the plant where the AMPC runs.

At equilibria of the take-off preparation (10 -> 80 kgf at lambda 0.82, then lambda 1.0): the
associated network's B rows and the LPV step response the QP optimises on (speed C, eq. 24)
against finite differences of the plant (dfls_ros.models.lpv_check). Thresholds are ~2x what
the committed file achieves (docs/models_report.md), to catch a regression in data or training.
"""

from __future__ import annotations

import numpy as np
import pytest

from dfls_ros.models import RBFModel
from dfls_ros.models.lpv_check import (
    _scaled,
    model_step_response,
    plant_jacobian,
    plant_step_response,
)
from dfls_ros.paths import repo_root

MODEL_DIR = repo_root() / "config" / "models"
POINTS = ((10.0, 0.82), (25.0, 0.82), (45.0, 0.82), (80.0, 0.82), (80.0, 1.0), (60.0, 0.9))


@pytest.fixture(scope="module")
def plant_points():
    from dfls_ros.plant import DFLSPlant, DuctedFan

    plant = DFLSPlant()
    fan = DuctedFan(plant.params)
    gear = float(plant.params.transmission.gear_ratio)
    out = []
    for thrust_kgf, lam in POINTS:
        u = np.array(plant.operating_point(thrust_kgf * 9.80665, lam))
        plant.reset(tuple(u))
        snap = plant.get_state()
        o = plant.output()
        x = np.array([o.engine_torque, o.engine_speed, o.lambda_])
        p, jac = plant_jacobian(plant, snap, u)
        g = plant_step_response(plant, snap, u)
        out.append((x, u, p, jac, g))
    return fan, gear, out


def _g_err(model, fan, gear, pts) -> np.ndarray:
    return np.array([np.linalg.norm(_scaled(model_step_response(model, x, u, "speed", fan, gear)
                                            - g)) / np.linalg.norm(_scaled(g))
                     for x, u, _, _, g in pts])


@pytest.mark.timeout(120)
def test_controller_rbf_matches_plant_at_takeoff_points(plant_points) -> None:
    fan, gear, pts = plant_points
    m = RBFModel.load(MODEL_DIR / "rbf_engine.npz")
    assert np.all(_g_err(m, fan, gear, pts) < 0.15)
    for x, u, p, jac, _ in pts:
        h = np.array([u[0], u[1], x[1], x[2]])
        jm = m.jacobian(h)
        rel = (jm[:, :2] - jac[:, :2]) / jac[:, :2]
        assert abs(rel[0, 0]) < 0.15, ("dQ/dTPS", x, rel)
        assert abs(rel[1, 0]) < 0.5, ("dn/dTPS", x, rel)      # 0.3 at idle, <= 0.06 above
        assert abs(rel[2, 0]) < 0.35, ("dlambda/dTPS", x, rel)
        assert abs(rel[2, 1]) < 0.15, ("dlambda/dm_fi", x, rel)
        e = m.predict(h) - p
        assert abs(e[0]) < 0.6 and abs(e[1]) < 0.6 and abs(e[2]) < 0.01, (x, e)


@pytest.mark.timeout(120)
def test_table2_rbf_is_not_a_controller_model(plant_points) -> None:
    """The paper-setting file (5 dB, envelope data): its speed row is persistence."""
    fan, gear, pts = plant_points
    m = RBFModel.load(MODEL_DIR / "rbf_paper_engine.npz")
    assert np.all(_g_err(m, fan, gear, pts) > 0.4)
    for x, u, _, jac, _ in pts:
        jm = m.jacobian(np.array([u[0], u[1], x[1], x[2]]))
        assert abs(jm[1, 0]) < 0.1 * jac[1, 0]        # dn(t+1)/dTPS ~ 0 vs the plant's ~1
