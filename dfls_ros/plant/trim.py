"""Trim: the constant inputs whose equilibrium gives a thrust and lambda (start-up inputs of a
run, operating points of the LPV checks). Plain numpy: no controller import, so the launcher
and the nodes pay only for the plant at start-up."""

from __future__ import annotations

from typing import Any

import numpy as np


def steady_state_inputs(
    plant: Any,
    thrust: float,
    lam: float,
    u_guess: tuple[float, float] = (30.0, 0.0025),
    tol: tuple[float, float] = (0.05, 2e-4),
    max_iter: int = 30,
) -> np.ndarray:
    """Inputs [TPS %, fuel kg/s] whose equilibrium has thrust [N] and lambda [-] (trim).

    Damped Newton on ``plant.steady_state`` in scaled inputs with a finite-difference
    Jacobian; the result is clipped to the actuator limits (so an unreachable target gives the
    nearest limit). ``tol`` = (thrust N, lambda).
    """
    lo = np.array(plant.u_min, dtype=float)
    hi = np.array(plant.u_max, dtype=float)
    if hasattr(plant, "operating_point"):  # the plant's exact inverse, when it has one
        try:
            return np.clip(np.asarray(plant.operating_point(thrust, lam), dtype=float), lo, hi)
        except ValueError:
            pass  # outside the actuator box: the nearest reachable point by Newton below
    span = hi - lo
    z = (np.clip(np.asarray(u_guess, float), lo, hi) - lo) / span
    target = np.array([thrust, lam])
    wy = np.array([1.0 / 100.0, 10.0])  # ~ equal scale for the residuals

    def res(zz: np.ndarray) -> np.ndarray:
        o = plant.steady_state(tuple(lo + np.clip(zz, 0.0, 1.0) * span))
        return np.array([o.thrust, o.lambda_]) - target

    r = res(z)
    for _ in range(max_iter):
        if abs(r[0]) < tol[0] and abs(r[1]) < tol[1]:
            break
        J = np.empty((2, 2))
        for i in range(2):
            dz = np.zeros(2)
            dz[i] = 1e-3 if z[i] < 0.5 else -1e-3
            J[:, i] = (res(z + dz) - r) / dz[i]
        step = np.linalg.lstsq(J * wy[:, None], -r * wy, rcond=None)[0]
        alpha = 1.0
        for _ in range(8):  # backtracking on the weighted residual
            zn = np.clip(z + alpha * step, 0.0, 1.0)
            rn = res(zn)
            if np.linalg.norm(rn * wy) < np.linalg.norm(r * wy):
                break
            alpha *= 0.5
        if np.allclose(zn, z):
            break
        z, r = zn, rn
    return lo + z * span
