r"""Disturbance estimator for offset-free tracking (switchable off = the paper's exact setting).

Entry points: :class:`EstimatorSettings`, :class:`DisturbanceEstimator`.

Disturbance model: constant (integrated white noise, as MATLAB's MPC assumes by default) terms
added to the prediction model and held over the horizon,

.. math::

    x(t+1) = f(x(t), u(t)) + d_x, \qquad y(t) = g(x(t)) + d_y .

The engine state x = [Q_eng, n, lambda] is measured (torque and speed unit, lambda sensor), so
both are seen directly in one-step innovations, each filtered by the steady-state Kalman gain of a
random walk seen through white noise, i.e. an exponential filter:

.. math::

    d_x \leftarrow d_x + L_x\,(x_{meas}(t) - f(x(t-1), u(t-1)) - d_x), \qquad
    d_y \leftarrow d_y + L_y\,(y_{meas}(t) - g(x_{meas}(t)) - d_y).

``d_x`` is the network's one-step prediction error; it is needed because with a *measured* state
a pure output disturbance cannot make the prediction consistent at a biased equilibrium (the free
response would still drift by the model's bias). ``d_y`` is nonzero only for the thrust (the fan
map vs the force meter: fan-model mismatch, a load on the meter); the lambda output *is* the
measured state, so its ``d_y`` stays 0. In steady state ``d_x`` makes the free response
stationary at the measured state and ``d_y`` makes its output equal the measured output, so the
QP's optimum has zero steady-state error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

__all__ = ["DisturbanceEstimator", "EstimatorSettings"]


@dataclass
class EstimatorSettings:
    """Gains of the disturbance estimator (0 <= gain <= 1 per step)."""

    enabled: bool = True
    """False: no disturbance terms at all (the paper's setting)."""
    state_gain: tuple[float, float, float] = (0.5, 0.5, 0.3)
    """L_x per state [Q_eng, n, lambda]."""
    output_gain: tuple[float, float] = (0.05, 0.0)
    """L_y per output [thrust, lambda] (lambda is the measured state: keep 0)."""
    state_gain_high: tuple[float, float, float] | None = None
    """If set, L_x is scheduled on the measured engine speed: ``state_gain`` below
    ``schedule_speed[0]``, ``state_gain_high`` above ``schedule_speed[1]``, linear between."""
    schedule_speed: tuple[float, float] = (250.0, 350.0)
    """Engine speed band [rad/s] of the gain schedule."""
    max_state: tuple[float, float, float] = (20.0, 50.0, 0.1)
    """Clip |d_x| [N.m, rad/s, -] so a bad stretch of data cannot run the model away."""
    max_output: tuple[float, float] = (200.0, 0.1)
    """Clip |d_y| [N, -]."""

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EstimatorSettings:
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown estimator settings {sorted(unknown)}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        if kw.get("schedule_speed") is not None and not (
                len(kw["schedule_speed"]) == 2
                and kw["schedule_speed"][0] < kw["schedule_speed"][1]):
            raise ValueError("schedule_speed must be [lo, hi] with lo < hi [rad/s]")
        s = cls(**kw)
        s.validate()
        return s

    def validate(self) -> None:
        for name in ("state_gain", "output_gain") + (
                ("state_gain_high",) if self.state_gain_high is not None else ()):
            g = np.asarray(getattr(self, name), dtype=float)
            if np.any(g < 0) or np.any(g > 1) or not np.all(np.isfinite(g)):
                raise ValueError(f"{name} must lie in [0, 1], got {g.tolist()}")
        if len(self.state_gain) != 3 or len(self.max_state) != 3:
            raise ValueError("state_gain and max_state need 3 entries [Q_eng, n, lambda]")
        if len(self.output_gain) != 2 or len(self.max_output) != 2:
            raise ValueError("output_gain and max_output need 2 entries [thrust, lambda]")


class DisturbanceEstimator:
    """Exponentially filtered one-step innovations -> (d_x, d_y); see the module docstring."""

    def __init__(self, settings: EstimatorSettings | None = None, nx: int = 3) -> None:
        self.s = settings or EstimatorSettings()
        self.s.validate()
        self.nx = nx
        if nx == 3:
            self._lx = np.asarray(self.s.state_gain, dtype=float)
            self._cx = np.asarray(self.s.max_state, dtype=float)
        else:  # a full-state model (successive linearisation): only the output disturbance
            self._lx = np.zeros(nx)
            self._cx = np.zeros(nx)
        self._ly = np.asarray(self.s.output_gain, dtype=float)
        self._lx_high = None
        if self.s.state_gain_high is not None and nx == 3:
            self._lx_high = np.asarray(self.s.state_gain_high, dtype=float)
        self._cy = np.asarray(self.s.max_output, dtype=float)
        self._ncx = -self._cx
        self._ncy = -self._cy
        self.reset()

    @property
    def enabled(self) -> bool:
        return bool(self.s.enabled)

    def reset(self) -> None:
        self.d_x = np.zeros(self.nx)
        self.d_y = np.zeros(2)

    def initialise(self, d_x: np.ndarray, d_y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Start from given estimates (e.g. the model's bias at a rest point: the plant starts
        at equilibrium, so ``x - f(x, u)`` is the one-step bias there), clipped."""
        if not self.s.enabled:
            return self.d_x, self.d_y
        self.d_x = np.clip(np.asarray(d_x, dtype=float) * (self._lx > 0), -self._cx, self._cx)
        self.d_y = np.clip(np.asarray(d_y, dtype=float) * (self._ly > 0), -self._cy, self._cy)
        return self.d_x, self.d_y

    def shift(self, dx: np.ndarray, dy0: float, full_state: bool = True) -> None:
        """The model now explains ``dx`` of the state and ``dy0`` [N] of the thrust (an
        online-adapted model): hand over what the disturbance estimates carried of it, so that
        model and estimator do not both correct the same error. ``d_x`` is shifted by ``dx``
        (bumpless; with ``full_state`` False only towards zero, as ``d_y``), ``d_y`` only
        towards zero (never past: when the estimate holds nothing, the model's correction
        acts at once)."""
        if not self.s.enabled:
            return
        d = self.d_x
        if full_state:
            d -= dx * (self._lx > 0)
        else:
            take = np.where(d * dx > 0, np.sign(d) * np.minimum(np.abs(dx), np.abs(d)), 0.0)
            d -= take * (self._lx > 0)
        np.minimum(np.maximum(d, self._ncx, out=d), self._cx, out=d)
        dy = float(self.d_y[0])
        if self._ly[0] > 0 and dy * dy0 > 0:
            self.d_y[0] = dy - math.copysign(min(abs(dy0), abs(dy)), dy)

    def update(
        self,
        x_meas: np.ndarray,
        x_pred: np.ndarray | None,
        y_meas: np.ndarray,
        y_model: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """One filter step.

        Parameters
        ----------
        x_meas : measured state now.
        x_pred : the model's bare one-step prediction of it, f(x(t-1), u(t-1)) (None: skip).
        y_meas : measured output now [thrust N, lambda].
        y_model : g(x_meas), the output map at the measured state (None: skip).

        Returns
        -------
        (d_x, d_y) : the current estimates (zeros when disabled).
        """
        if not self.s.enabled:
            return self.d_x, self.d_y
        if x_pred is not None:
            d = self.d_x
            lx = self._lx
            if self._lx_high is not None:
                lo, hi = self.s.schedule_speed
                w = min(max((float(x_meas[1]) - lo) / (hi - lo), 0.0), 1.0)
                lx = self._lx + w * (self._lx_high - self._lx)
            d += lx * (x_meas - x_pred - d)
            np.minimum(np.maximum(d, self._ncx, out=d), self._cx, out=d)
        if y_model is not None:
            d = self.d_y
            d += self._ly * (y_meas - y_model - d)
            np.minimum(np.maximum(d, self._ncy, out=d), self._cy, out=d)
        return self.d_x, self.d_y
