"""The RBF associated network (eqs. 15.3-15.4) against the true plant along a closed loop.

What the AMPC needs from the network is not a low one-step MAPE but the right Jacobian: A and B
of eqs. (22)-(23) and, through them and C (eq. 24), the step response the QP optimises on. This
module measures both on the plant itself (``dfls_ros.plant.DFLSPlant``, no ROS):

* :func:`closed_loop_points`: states along a closed-loop run (default: the successive-
  linearisation MPC on the take-off preparation profile, a trajectory that does not depend on
  the network under test), replayed on a fresh plant to recover the full plant state;
* :func:`plant_jacobian`: central finite differences of the plant's one-step map
  h = [TPS, m_fi, n, lambda](t) -> p = [Q_eng, n, lambda](t+1), dt = 0.1 s. TPS, m_fi: the
  input held over the step; n: the shaft speed state. lambda(t) is not a plant state (it is
  air / fuel at the ports), so its derivative needs a direction in the hidden states: the
  wall-film mass m_ff, the one slow fuel state (tau_f = 0.25 s), with the fast delay chain
  moved to its quasi-steady value (each stage + d m_ff / tau_f): a change of the fuel reaching
  the cylinders that persists into the next sample, which is what lambda(t) carries in the
  training data;
* :func:`plant_step_response`: d y(t+j) / d u for j = 1 .. N2 of the plant (u held from t),
  y = [thrust, lambda]: what the QP's G matrix (``qp.prediction_matrices``) should be;
* :func:`model_step_response`: the same from an LPV model (``control.lpv.EngineLPV`` with the
  'speed' or 'power' C of eq. (24)), and :func:`compare` (summary numbers for the report).

Step-response errors are relative Frobenius norms on the scaled signals of ``config/ampc.yaml``
(inputs and outputs mapped to [-1, 1] by their ranges): ||G_model - G_plant|| / ||G_plant||.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "TrajectoryPoint",
    "closed_loop_points",
    "compare",
    "model_step_response",
    "plant_jacobian",
    "plant_step_response",
]

#: scaled-signal half ranges (TPS %, fuel kg/s) and (thrust N, lambda), as config/ampc.yaml
_SU = np.array([85.0, 0.0044]) / 2.0
_SY = np.array([150.0 * 9.80665, 0.58]) / 2.0
_I_PM, _I_FILM, _I_OMEGA = 0, 1, 5    # plant state indices (dfls_ros.plant.dfls.STATE_NAMES)


@dataclass
class TrajectoryPoint:
    """One sample of a closed-loop run: plant snapshot at t, input applied over [t-1, t]."""

    t: float
    snapshot: np.ndarray
    u_prev: np.ndarray
    x: np.ndarray
    """[Q_eng N.m, n rad/s, lambda] at t."""

    @property
    def h(self) -> np.ndarray:
        """The AMPC's linearisation input [TPS, m_fi, n, lambda] = [u(t-1), n(t), lambda(t)]."""
        return np.array([self.u_prev[0], self.u_prev[1], self.x[1], self.x[2]])


def _plant(params: Any = None) -> Any:
    from dfls_ros.plant import DFLSPlant, load_plant_params

    return DFLSPlant(params if params is not None else load_plant_params())


def _state_out(plant: Any) -> np.ndarray:
    o = plant.output()
    return np.array([o.engine_torque, o.engine_speed, o.lambda_])


def closed_loop_points(
    profile: str = "takeoff_preparation",
    controller: str = "sl-mpc",
    seed: int = 0,
    every: int = 5,
    t_min: float = 2.0,
) -> list[TrajectoryPoint]:
    """Points every ``every`` samples from ``t_min`` on, of a ``dfls-sim`` closed loop.

    The run's inputs are replayed on a fresh nominal plant started where ``dfls-sim`` starts
    it (the trim of the profile's first reference), which reproduces the run's plant states
    exactly (the plant is deterministic; profiles with plant-parameter disturbances are not
    supported).
    """
    from dfls_ros.plant.trim import steady_state_inputs
    from dfls_ros.sim import run_closed_loop

    res = run_closed_loop(profile, controller=controller, seed=seed)
    plant = _plant()
    u0 = steady_state_inputs(plant, float(res.reference[0, 0]), float(res.reference[0, 1]))
    plant.reset(tuple(u0))
    pts = []
    u_prev = np.asarray(u0, dtype=float)
    for k, tk in enumerate(res.t):
        if tk >= t_min - 1e-9 and k % every == 0:
            pts.append(TrajectoryPoint(float(tk), plant.get_state(), u_prev.copy(),
                                       _state_out(plant)))
        plant.step(tuple(res.inputs[k]), 0.1)
        u_prev = np.asarray(res.inputs[k], dtype=float)
    return pts


def _step(plant: Any, snap: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    plant.set_state(snap)
    plant.step((float(u[0]), float(u[1])), dt)
    return _state_out(plant)


def plant_jacobian(
    plant: Any, snap: np.ndarray, u: np.ndarray, dt: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """(p (3,), dp/dh (3, 4)) of the plant's one-step map at a snapshot, physical units.

    Columns [TPS, m_fi, n, lambda] (see the module docstring for the lambda direction).
    """
    u = np.asarray(u, dtype=float)
    p = _step(plant, snap, u, dt)
    jac = np.empty((3, 4))
    for i, du in enumerate((0.05, 2e-6)):
        e = np.zeros(2)
        e[i] = du
        jac[:, i] = (_step(plant, snap, u + e, dt) - _step(plant, snap, u - e, dt)) / (2 * du)
    dn = 0.5
    s1, s2 = snap.copy(), snap.copy()
    s1[_I_OMEGA] += dn
    s2[_I_OMEGA] -= dn
    jac[:, 2] = (_step(plant, s1, u, dt) - _step(plant, s2, u, dt)) / (2 * dn)
    tau_f = float(plant.params.fuel.tau_film)
    dm = 1e-3 * max(abs(float(snap[_I_FILM])), 1e-7)
    s1, s2 = snap.copy(), snap.copy()
    s1[_I_FILM] += dm
    s1[_I_FILM + 1:_I_OMEGA] += dm / tau_f
    s2[_I_FILM] -= dm
    s2[_I_FILM + 1:_I_OMEGA] -= dm / tau_f
    plant.set_state(s1)
    lam1 = plant.output().lambda_
    plant.set_state(s2)
    lam2 = plant.output().lambda_
    jac[:, 3] = (_step(plant, s1, u, dt) - _step(plant, s2, u, dt)) / (lam1 - lam2)
    return p, jac


def plant_step_response(
    plant: Any, snap: np.ndarray, u: np.ndarray, n2: int = 8, dt: float = 0.1
) -> np.ndarray:
    """(n2, 2, 2): d [thrust N, lambda](t+j) / d [TPS %, m_fi kg/s], u held from t."""
    u = np.asarray(u, dtype=float)

    def run(uu: np.ndarray) -> np.ndarray:
        plant.set_state(snap)
        ys = np.empty((n2, 2))
        for j in range(n2):
            o = plant.step((float(uu[0]), float(uu[1])), dt)
            ys[j] = (o.thrust, o.lambda_)
        return ys

    g = np.empty((n2, 2, 2))
    for i, du in enumerate((0.2, 1e-5)):
        e = np.zeros(2)
        e[i] = du
        g[:, :, i] = (run(u + e) - run(u - e)) / (2 * du)
    return g


def model_step_response(
    engine: Any, x: np.ndarray, u: np.ndarray, output_map: str, fan: Any, gear: float,
    n2: int = 8,
) -> np.ndarray:
    """(n2, 2, 2) step response C S_j B of the LPV model the AMPC builds at (x, u)."""
    from dfls_ros.control.lpv import EngineLPV, make_output_map
    from dfls_ros.control.qp import prediction_matrices

    lpv = EngineLPV(engine, make_output_map(output_map, fan, 1.0 / gear))
    lin = lpv.linearise(np.asarray(x, float), np.asarray(u, float))
    csb, _ = prediction_matrices(lin.A, lin.B, lin.C, lin.x1 - lin.x0, n2, 1)
    return csb[:n2]


def _scaled(g: np.ndarray) -> np.ndarray:
    return g * _SU[None, None, :] / _SY[None, :, None]


def compare(
    models: Mapping[str, Any],
    points: list[TrajectoryPoint] | None = None,
    n2: int = 8,
) -> dict[str, Any]:
    """Jacobian and step-response errors of each model along the points, plus the plant's.

    Returns ``{"t": [...], "plant": {"p", "J": (P,3,4), "G": (P,n2,2,2),
    "power_map_err_pct": (P,)}, name: {"J", "pred_mae": (3,), "jac_rel_err": (3,4),
    "G_err": {map: (median, max)}}}``. ``power_map_err_pct`` is the error of the paper's
    power-matched thrust T_DF(Q_eng omega) against the plant's thrust at each point (the C of
    ``output_map: power`` is exact only where it is zero: at equilibrium).
    ``jac_rel_err`` = median |J_model - J_plant| / median |J_plant| per entry.
    """
    from dfls_ros.plant import DuctedFan

    pts = points if points is not None else closed_loop_points()
    plant = _plant()
    fan = DuctedFan(plant.params)
    gear = float(plant.params.transmission.gear_ratio)
    pj = [plant_jacobian(plant, pt.snapshot, pt.u_prev) for pt in pts]
    p_true = np.array([a for a, _ in pj])
    j_true = np.array([b for _, b in pj])
    g_true = np.array([plant_step_response(plant, pt.snapshot, pt.u_prev, n2) for pt in pts])
    pm_err = []
    for pt in pts:
        plant.set_state(pt.snapshot)
        o = plant.output()
        pm_err.append(100.0 * (fan.thrust_from_shaft(o.engine_torque, o.engine_speed)
                               - o.thrust) / o.thrust)
    out: dict[str, Any] = {"t": [pt.t for pt in pts], "plant": {
        "p": p_true, "J": j_true, "G": g_true, "power_map_err_pct": np.array(pm_err)}}
    scale = np.median(np.abs(j_true), axis=0)

    def g_err(model: Any) -> dict[str, tuple[float, float]]:
        res = {}
        for cmap in ("speed", "power"):
            e = []
            for pt, gt in zip(pts, g_true, strict=True):
                gm = model_step_response(model, pt.x, pt.u_prev, cmap, fan, gear, n2)
                e.append(np.linalg.norm(_scaled(gm - gt)) / np.linalg.norm(_scaled(gt)))
            res[cmap] = (float(np.median(e)), float(np.max(e)))
        return res

    for name, model in models.items():
        h = np.array([pt.h for pt in pts])
        jm = np.asarray(model.jacobian(h))
        pm = np.asarray(model.predict(h))
        out[name] = {
            "J": jm,
            "pred_mae": np.mean(np.abs(pm - p_true), axis=0),
            "jac_rel_err": np.median(np.abs(jm - j_true), axis=0) / np.maximum(scale, 1e-12),
            "G_err": g_err(model),
        }
    return out
