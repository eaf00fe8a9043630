"""A small synthetic engine-and-fan system with the DFLS's structure, for controller tests.

Entry points: :class:`SyntheticEngine` (``predict``, ``lpv_matrices`` like the RBF model),
:class:`SyntheticFan` (``thrust_from_shaft_grad``, ``thrust_at_speed``), :class:`SyntheticPlant`
(the same equations with optional parameter mismatch, stepped in closed loop).

Not the DFLS plant (that is :mod:`dfls_ros.plant`): qualitatively similar, cheap, analytic, so
the QP, LPV, estimator and fallback logic can be tested without the trained network.

State x = [Q_eng N.m, n rad/s, lambda], input u = [TPS %, fuel kg/s], dt = 0.1 s:

* air flow ``m_a = m_max (1 - exp(-TPS / tps0))``, lambda relaxes to ``m_a / (L_th m_f)``;
* torque ``Q = H_u eta(lambda) m_f / n - Q_f`` with ``eta = eta0 (1 - k (lambda - 0.95)^2)``;
* shaft ``n+ = n + dt (Q - k_p n^2) / I`` (fan load ~ n^2);
* thrust of the fan absorbing ``P = Q n``: ``T = c_T P^(2/3)`` (momentum theory).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

__all__ = ["SyntheticEngine", "SyntheticFan", "SyntheticParams", "SyntheticPlant"]


@dataclass(frozen=True)
class SyntheticParams:
    """Parameters of the synthetic system (SI)."""

    dt: float = 0.1
    m_max: float = 0.06
    tps0: float = 30.0
    l_th: float = 14.7
    h_u: float = 43.0e6
    eta0: float = 0.22
    k_eta: float = 1.5
    q_f: float = 4.0
    inertia: float = 0.35
    k_p: float = 1.5e-4
    alpha_lambda: float = 0.6
    c_t: float = 1.0


def _torque(p: SyntheticParams, fuel: float, n: float, lam: float) -> float:
    eta = p.eta0 * (1.0 - p.k_eta * (lam - 0.95) ** 2)
    return p.h_u * eta * fuel / max(n, 50.0) - p.q_f


def _step(p: SyntheticParams, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    q, n, lam = float(x[0]), float(x[1]), float(x[2])
    tps, fuel = float(u[0]), float(u[1])
    m_a = p.m_max * (1.0 - np.exp(-tps / p.tps0))
    lam1 = lam + p.alpha_lambda * (m_a / (p.l_th * fuel) - lam)
    q_now = _torque(p, fuel, n, lam)
    n1 = n + p.dt * (q_now - p.k_p * n * n) / p.inertia
    q1 = _torque(p, fuel, n1, lam1)
    del q
    return np.array([q1, n1, lam1])


class SyntheticEngine:
    """Engine one-step model h = [TPS, m_fi, n, lambda] -> p = [Q(t+1), n(t+1), lambda(t+1)],
    with the RBF model's ``lpv_matrices`` interface (central finite-difference Jacobian)."""

    def __init__(self, params: SyntheticParams | None = None) -> None:
        self.p = params or SyntheticParams()
        self._rel = np.array([1e-3, 1e-6, 1e-2, 1e-5])

    def predict(self, h: np.ndarray) -> np.ndarray:
        h = np.asarray(h, dtype=float)
        return _step(self.p, np.array([0.0, h[2], h[3]]), h[:2])

    def jacobian(self, h: np.ndarray) -> np.ndarray:
        h = np.asarray(h, dtype=float)
        J = np.empty((3, 4))
        for i in range(4):
            e = np.zeros(4)
            e[i] = self._rel[i]
            J[:, i] = (self.predict(h + e) - self.predict(h - e)) / (2.0 * self._rel[i])
        return J

    def lpv_matrices(self, h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        J = self.jacobian(h)
        A = np.zeros((3, 3))
        A[:, 1:] = J[:, 2:]
        return A, J[:, :2].copy(), self.predict(h)


class SyntheticFan:
    """T = c_T (Q n)^(2/3) and its gradient (the power-matched map of the synthetic system)."""

    def __init__(self, c_t: float = 1.0) -> None:
        self.c_t = c_t

    def thrust_from_shaft_grad(self, q: float, n: float) -> tuple[float, float, float]:
        P = q * n
        if P <= 0.0:
            return 0.0, 0.0, 0.0
        T = self.c_t * P ** (2.0 / 3.0)
        dT_dP = (2.0 / 3.0) * T / P
        return T, dT_dP * n, dT_dP * q

    def thrust_from_shaft(self, q: float, n: float) -> float:
        return self.thrust_from_shaft_grad(q, n)[0]


class SyntheticPlant:
    """The synthetic system as a plant (optionally mismatched), with ``step(u) -> output``.

    ``thrust_offset`` is an additive true-thrust disturbance [N].
    """

    def __init__(self, params: SyntheticParams | None = None, thrust_offset: float = 0.0):
        self.p = params or SyntheticParams()
        self.fan = SyntheticFan(self.p.c_t)
        self.thrust_offset = thrust_offset
        self.x = np.array([0.0, 300.0, 1.0])

    def mismatched(self, **changes: float) -> SyntheticPlant:
        return SyntheticPlant(replace(self.p, **changes), self.thrust_offset)

    def steady_state(self, u: np.ndarray, iters: int = 400) -> np.ndarray:
        x = np.array([10.0, 400.0, 1.0])
        for _ in range(iters):
            x = _step(self.p, x, np.asarray(u, float))
        return x

    def reset(self, u: np.ndarray) -> np.ndarray:
        self.x = self.steady_state(u)
        return self.output()

    def step(self, u: np.ndarray) -> np.ndarray:
        self.x = _step(self.p, self.x, np.asarray(u, float))
        return self.output()

    def output(self) -> np.ndarray:
        """[Q, n, lambda, thrust]."""
        T = self.fan.thrust_from_shaft(self.x[0], self.x[1]) + self.thrust_offset
        return np.array([self.x[0], self.x[1], self.x[2], T])
