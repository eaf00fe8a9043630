r"""The LPV prediction model of the AMPC, eqs. (17)-(25): A, B from the RBF associated network,
C from the ducted-fan model, D = 0.

Entry points: :class:`Linearisation` (one operating point), :class:`EngineLPV` (RBF network +
output map), :class:`PowerMatchedOutput` and :class:`SpeedOutput` (the two C-matrix choices),
:class:`FunctionLPV` (any f, g with Jacobians: synthetic systems in tests).

State, input and output (eqs. (19)-(21)):
:math:`x = [Q_{eng}, n, \lambda]`, :math:`u = [TPS, \dot m_{fi}]`,
:math:`y = [T_{DF}, \lambda]`.

* :math:`A = \partial x(t+1)/\partial x(t)` (zero first column), :math:`B = \partial x(t+1) /
  \partial u(t)`: the RBF Jacobian, eqs. (22)-(23), (15.3); :math:`x_1 = f(x_0, u_{-1})`: the
  network's own one-step prediction, the affine term that makes the model exact at the
  linearisation point.
* :math:`C = \partial y(t+1)/\partial x(t+1)`, eq. (24), evaluated at :math:`x_1`:

  - ``power`` (the paper's): the quasi-static power-matched map
    :math:`T = T_{DF}(Q_{eng}\,\omega)`, ``C = [[dT/dQ, dT/dn, 0], [0, 0, 1]]``;
  - ``speed``: the thrust as the fan-speed function it physically is,
    :math:`T = T_{DF}(r\,n)` with the belt ratio r, ``C = [[0, dT/dn, 0], [0, 0, 1]]``.

  Both are exact at equilibrium; they differ in transients (the power map credits the fan with
  the power that is still accelerating the shaft). The choice is measured in
  ``docs/control_report.md``.
* :math:`D = 0`, eq. (25).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

__all__ = [
    "EngineLPV",
    "FunctionLPV",
    "LPVSource",
    "Linearisation",
    "OutputMap",
    "PowerMatchedOutput",
    "SpeedOutput",
    "make_output_map",
]


@dataclass
class Linearisation:
    """LPV model at one operating point (physical units).

    Attributes
    ----------
    A, B, C : arrays (nx, nx), (nx, nu), (ny, nx)
    x0 : (nx,) the state linearised at;  u0 : (nu,) the input linearised at
    x1 : (nx,) the model's one-step prediction f(x0, u0)
    y1 : (ny,) the output map at x1, g(x1)
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    x0: np.ndarray
    u0: np.ndarray
    x1: np.ndarray
    y1: np.ndarray


class LPVSource(Protocol):
    """Anything that linearises the prediction model at (x, u)."""

    nx: int

    def linearise(self, x: np.ndarray, u: np.ndarray) -> Linearisation: ...


class OutputMap(Protocol):
    """y = g(x) and C = dg/dx for x = [Q_eng, n, lambda]."""

    name: str

    def output_and_grad(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


class PowerMatchedOutput:
    """The paper's C, eq. (24): thrust of the fan absorbing the brake power Q_eng * omega.

    Parameters
    ----------
    fan
        Object with ``thrust_from_shaft_grad(Q_eng, omega) -> (T, dT/dQ, dT/domega)``
        (:class:`dfls_ros.plant.fan.DuctedFan`).
    """

    name = "power"

    def __init__(self, fan) -> None:
        self.fan = fan

    def output_and_grad(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        T, dq, dn = self.fan.thrust_from_shaft_grad(float(x[0]), float(x[1]))
        C = np.array([[dq, dn, 0.0], [0.0, 0.0, 1.0]])
        return np.array([T, x[2]]), C


class SpeedOutput:
    """Speed-based C: T = thrust_at_speed(ratio * n), C = [[0, dT/dn, 0], [0, 0, 1]].

    Parameters
    ----------
    fan
        Object with ``thrust_at_speed(fan_speed) -> T`` [N].
    ratio : float
        Fan speed per engine speed (belt drive), -.
    """

    name = "speed"

    def __init__(self, fan, ratio: float, rel_step: float = 1e-4) -> None:
        if not ratio > 0:
            raise ValueError(f"ratio must be > 0, got {ratio}")
        self.fan, self.ratio, self.rel_step = fan, float(ratio), rel_step

    def output_and_grad(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = self.ratio * float(x[1])
        h = max(abs(w), 1.0) * self.rel_step
        T = self.fan.thrust_at_speed(w)
        dT = (self.fan.thrust_at_speed(w + h) - self.fan.thrust_at_speed(w - h)) / (2.0 * h)
        C = np.array([[0.0, dT * self.ratio, 0.0], [0.0, 0.0, 1.0]])
        return np.array([T, x[2]]), C


def make_output_map(kind: str, fan, ratio: float | None = None) -> OutputMap:
    """``power`` -> :class:`PowerMatchedOutput`, ``speed`` -> :class:`SpeedOutput`."""
    if kind == "power":
        return PowerMatchedOutput(fan)
    if kind == "speed":
        if ratio is None:
            raise ValueError("the speed output map needs the fan/engine speed ratio")
        return SpeedOutput(fan, ratio)
    raise ValueError(f"output map must be 'power' or 'speed', got {kind!r}")


class EngineLPV:
    """LPV model from an engine network and an output map, eqs. (17)-(25).

    Parameters
    ----------
    engine
        Model with ``lpv_matrices(h) -> (A 3x3, B 3x2, p)`` for h = [TPS, m_fi, n, lambda]
        (:class:`dfls_ros.models.rbf.RBFModel`).
    output : OutputMap
    shaft : ShaftRow, optional
        If given, the speed row of A, B and x1 comes from the shaft equation driven by the
        network's torque (:class:`ShaftRow`) instead of the network's own speed output.
    """

    nx = 3

    def __init__(self, engine, output: OutputMap, shaft: ShaftRow | None = None) -> None:
        self.engine, self.output, self.shaft = engine, output, shaft
        self._h = np.empty(4)

    def linearise(self, x: np.ndarray, u: np.ndarray) -> Linearisation:
        """A, B, x1 from the RBF associated network at h = [u, n, lambda]; C, y1 at x1."""
        h = self._h
        h[0], h[1], h[2], h[3] = u[0], u[1], x[1], x[2]
        A, B, x1 = self.engine.lpv_matrices(h)
        if self.shaft is not None:
            self.shaft.replace_speed_row(A, B, x1, float(x[1]))
        y1, C = self.output.output_and_grad(x1)
        return Linearisation(A, B, C, np.asarray(x, dtype=float), np.asarray(u, dtype=float),
                             x1, y1)


class ShaftRow:
    r"""Speed row from the crankshaft equation, eq. (1), driven by the network's torque.

    .. math::

        n(t+1) = n(t) + \frac{\Delta t}{I}\left(Q_{eng}(t+1) - \frac{P_{fan}(n(t)/g)}{n(t)}
        \right), \qquad I = I_{engine} + I_{fan}/g^2,

    with :math:`Q_{eng}(t+1)` the network's torque prediction (its first output) and the fan's
    absorbed power :math:`P_{fan}` (eqs. 5-6) at the fan speed n/g. Its derivatives follow by
    the chain rule from the torque row of the network Jacobian:
    :math:`\partial n^+/\partial (u, \lambda) = (\Delta t / I)\,\partial Q^+/\partial (u,
    \lambda)`, :math:`\partial n^+/\partial n = 1 + (\Delta t / I)(\partial Q^+/\partial n -
    dQ_{load}/dn)`.

    Why: the shaft dynamics are known physics (the same fan model that gives C), whatever the
    network learnt of the speed. An earlier network, trained on noisier one-step data, had
    learnt the speed as almost pure persistence (n(t+1) ~ n(t): the one-step change is ~1 % of
    n), a speed row with no inertia and ~zero input gain. With the shipped network the
    network's own speed row tracks as well (docs/control_report.md, the ablation); the shaft
    row is kept as the robust choice.
    """

    def __init__(self, fan, gear_ratio: float, inertia: float, dt: float) -> None:
        if not (gear_ratio > 0 and inertia > 0 and dt > 0):
            raise ValueError("ShaftRow needs gear_ratio, inertia and dt > 0")
        self.fan, self.g, self.inertia, self.dt = fan, float(gear_ratio), float(inertia), dt
        self._k = dt / inertia

    def load_torque(self, n: float) -> float:
        """Fan load reflected to the crankshaft [N.m] at engine speed n [rad/s]."""
        return self.fan.power_at_speed(n / self.g) / max(n, 1.0)

    def replace_speed_row(self, A: np.ndarray, B: np.ndarray, x1: np.ndarray, n: float) -> None:
        """Overwrite row 1 (speed) of A, B and x1 in place."""
        k = self._k
        hstep = max(abs(n), 1.0) * 1e-4
        dload = (self.load_torque(n + hstep) - self.load_torque(n - hstep)) / (2.0 * hstep)
        x1[1] = n + k * (x1[0] - self.load_torque(n))
        A[1, 0] = 0.0
        A[1, 1] = 1.0 + k * (A[0, 1] - dload)
        A[1, 2] = k * A[0, 2]
        B[1, :] = k * B[0, :]


class FunctionLPV:
    """LPV model of x+ = f(x, u), y = g(x) given with their Jacobians (synthetic systems).

    Parameters
    ----------
    f : callable (x, u) -> (x1, A, B)
    g : callable x -> (y, C)
    nx : int
    """

    def __init__(
        self,
        f: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]],
        g: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
        nx: int,
    ) -> None:
        self.f, self.g, self.nx = f, g, nx

    def linearise(self, x: np.ndarray, u: np.ndarray) -> Linearisation:
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        x1, A, B = self.f(x, u)
        y1, C = self.g(x1)
        return Linearisation(np.asarray(A, float), np.asarray(B, float), np.asarray(C, float),
                             x, u, np.asarray(x1, float), np.asarray(y1, float))


class FrozenLPV:
    """A linearisation frozen at one operating point: the linear MPC baseline's model.

    The affine prediction is re-centred on the current (x, u) with the *frozen* matrices:
    ``x1 = x1* + A (x - x0*) + B (u - u0*)``, ``y1 = y1* + C (x1 - x1*)``.
    """

    def __init__(self, lin: Linearisation) -> None:
        self.lin = lin
        self.nx = lin.A.shape[0]

    def linearise(self, x: np.ndarray, u: np.ndarray) -> Linearisation:
        L = self.lin
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        x1 = L.x1 + L.A @ (x - L.x0) + L.B @ (u - L.u0)
        y1 = L.y1 + L.C @ (x1 - L.x1)
        return Linearisation(L.A, L.B, L.C, x, u, x1, y1)
