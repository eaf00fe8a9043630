r"""Condensed MPC quadratic programme of the paper's cost, eq. (16), solved with OSQP.

Entry points: :class:`MPCSettings` (horizons, weights, limits, scaling, solver tolerances),
:class:`AffineModel` (one step's linear prediction model), :func:`prediction_matrices`
(vectorised condensing), :class:`CondensedQP` (OSQP set up once, then ``solve(model, ref)``).

Prediction model (affine, in deviations from the linearisation point)
--------------------------------------------------------------------
With the current state :math:`x_0`, the previous input :math:`u_{-1}` and the model's own
one-step prediction :math:`x_1 = f(x_0, u_{-1})`, write :math:`\delta x_j = x_j - x_0`,
:math:`\delta u_j = u_j - u_{-1}`:

.. math::

    \delta x_{j+1} = A\,\delta x_j + B\,\delta u_j + c, \qquad c = x_1 - x_0 \;(+\,d_x),
    \qquad \delta x_0 = 0,

    y_j = y_1 + C(\delta x_j - c) + d_y ,

so the prediction is exact at the linearisation point (:math:`y_1 = g(x_1)` for
:math:`\delta u = 0`), eqs. (17)-(18) with the affine term. The input moves
:math:`\Delta u_m = u_m - u_{m-1}`, m = 0 .. Nc-1, are the decision variables; the input is
held after Nc. Condensing (``S_k = I + A + ... + A^{k-1}``):

.. math::

    Y = Y_f + G\,\Delta U, \quad G_{jm} = C S_{j-m} B \;(m < j), \quad
    Y_{f,j} = y_1 + C (S_j - I) c + d_y, \quad j = N_1 .. N_2 .

Cost, eq. (16), on scaled signals (each signal mapped affinely so its range ``[lo, hi]`` in
``MPCSettings.scale_*`` becomes [-1, 1]; the increments only see the factor ``2/(hi - lo)``):

.. math::

    Z = \epsilon \sum_{j=N_1}^{N_2} \|\tilde y_j - \tilde r_j\|^2
        + \xi \sum_{m=0}^{N_c-1} \|\Delta\tilde u_m\|^2
        + \rho_2 \|s\|^2 + \rho_1 \mathbf 1^T s .

QP variables ``z = [Delta u~_0 .. Delta u~_{Nc-1}, s_hi (ny), s_lo (ny)]`` (``Nc*nu + 2 ny``):
one upper and one lower slack per output, shared by all predicted samples. Constraints, rows in
this order:

1. hard input limits ``u_min <= u_{-1} + sum_{i<=m} Delta u_i <= u_max``, m < Nc (``Nc*nu``);
2. soft output limits, one two-sided row per predicted output,
   ``y~_min <= y~_j - s_hi + s_lo <= y~_max`` (``N*ny``);
3. ``s_hi, s_lo >= 0`` (``2 ny``).

The slacks enter the cost as :math:`\rho_2 \|s\|^2 + \rho_1 \mathbf 1^T s` with large
weights, so they are zero whenever the limits can be met and the QP is always feasible.

OSQP is set up once with the full (dense) sparsity pattern of P (upper triangle) and A, structural
zeros stored explicitly, and each step only calls ``update(q, l, u, Px, Ax)``; it is warm-started
from the shifted previous plan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from dfls_ros.units import KGF

_OK_STATUS = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
_TIME_LIMIT = osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED

__all__ = ["AffineModel", "CondensedQP", "MPCSettings", "QPResult", "prediction_matrices"]


@dataclass
class MPCSettings:
    """Horizons, weights, limits, scaling and solver settings of the MPC (SI units).

    Defaults are the paper's (section 4.3); ``config/ampc.yaml`` holds the values in use.
    """

    dt: float = 0.1
    """Control period [s] (the network's sampling interval)."""
    n1: int = 1
    """First predicted sample in the tracking cost, N1."""
    n2: int = 8
    """Last predicted sample in the tracking cost (prediction horizon), N2."""
    nc: int = 3
    """Control horizon Nc: number of free input moves; the input is held afterwards."""
    epsilon: float = 0.8
    """Weight of the scaled output tracking errors, eq. (16)."""
    xi: float = 0.5
    """Weight of the scaled input increments, eq. (16)."""
    output_weights: tuple[float, float] = (1.0, 1.0)
    """Relative weights [thrust, lambda] inside the epsilon term (paper: equal)."""
    move_steps: tuple[int, ...] = ()
    """Samples (0-based, increasing, < n2) at which the Nc free input moves act; empty = the
    paper's 0 .. Nc-1 (then held). Move blocking spreads the same Nc degrees of freedom over the
    horizon, e.g. (0, 2, 5)."""
    tail: str | tuple[str, str] = "hold"
    """Input after the Nc moves: 'hold' (the paper, MATLAB: u constant) or 'ramp' (u keeps
    changing by the last move each sample: the same Nc degrees of freedom, but a ramp
    reference is reachable without front-loading; hard input limits then apply at every
    predicted sample); one value for both inputs or a pair [TPS, fuel]."""
    input_weights: tuple[float, float] = (1.0, 1.0)
    """Relative weights [TPS, fuel] inside the xi term (paper: equal)."""
    reference: str = "preview"
    """Reference over the horizon, eq. (16): 'preview' (the profile's future r(k+j), j = N1 ..
    N2: the controller looks ahead) or 'hold' (the set-point of the first predicted sample,
    r(k+1), held over the horizon: a controller without look-ahead; the paper does not say
    which, its lag-dominated error range matches 'hold', docs/control_report.md)."""
    thrust_error: str = "absolute"
    """'absolute' (the paper: thrust error scaled by the fixed range ``scale_y``) or
    'relative': each predicted thrust error is additionally weighted by
    ``(T_norm / max(T_ref_j, T_floor))^2`` with ``T_norm`` half the thrust scaling range, i.e.
    the cost penalises the *relative* error (what the paper reports and the targets bound)
    and equals the absolute one at T_ref = T_norm (75 kgf)."""
    thrust_floor: float = 5.0 * KGF
    """T_floor [N] of the relative thrust error weighting (no blow-up near zero thrust)."""
    u_min: tuple[float, float] = (5.0, 0.0011)
    """Hard lower input limits [TPS %, fuel kg/s]."""
    u_max: tuple[float, float] = (90.0, 0.0055)
    """Hard upper input limits [TPS %, fuel kg/s]."""
    y_min: tuple[float, float] = (0.0, 0.68)
    """Soft lower output limits [thrust N, lambda]."""
    y_max: tuple[float, float] = (150.0 * KGF, 1.26)
    """Soft upper output limits [thrust N, lambda]."""
    scale_u: tuple[tuple[float, float], tuple[float, float]] = ((5.0, 90.0), (0.0011, 0.0055))
    """Range [lo, hi] per input mapped to [-1, 1] for the cost."""
    scale_y: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 150.0 * KGF), (0.68, 1.26))
    """Range [lo, hi] per output mapped to [-1, 1] for the cost."""
    slack_quadratic: float = 1.0e3
    """rho_2: quadratic penalty on the scaled output-limit slacks."""
    slack_linear: float = 1.0e2
    """rho_1: linear (exact) penalty on the scaled output-limit slacks."""
    eps_abs: float = 1.0e-4
    """OSQP absolute tolerance, scaled units (1e-4 of half the lambda range = 3e-5 in lambda,
    0.0075 kgf in thrust)."""
    eps_rel: float = 1.0e-4
    """OSQP relative tolerance."""
    max_iter: int = 400
    """OSQP iteration limit; hitting it counts as a solver failure (fallback)."""
    polishing: bool = False
    """OSQP solution polishing (exact active set after ADMM). Measured on the take-off loop:
    identical tracking (to 0.02 %) and +12 us/step (8 %), so off; at eps 1e-4 ADMM converges
    in 25-75 iterations even with active input limits. It pays at tight tolerances (1e-6 needs
    hundreds of iterations on active limits without it)."""
    check_termination: int = 10
    """OSQP checks convergence every this many iterations (its default 25 makes 25 the
    minimum; measured: 10 saves ~7 % of the step time, same solutions)."""
    rho: float = 0.1
    """OSQP initial ADMM step size."""
    adaptive_rho: bool = True
    """OSQP adaptive rho."""
    time_limit: float = 0.0
    """OSQP time limit per solve [s]; 0 = from the period budget, ``time_budget * dt``."""
    time_budget: float = 0.0
    """Fraction of the control period the solver may use when ``time_limit`` is 0 (0 = no
    limit). A solve stopped by it (OSQP_TIME_LIMIT_REACHED) is not accepted: the controller
    falls back to its shifted plan and counts it (``CondensedQP.time_limit_hits``). Solves take
    20-80 us of CPU; the limit is wall-clock, so only a preempted solve reaches it (measured on
    this shared host, niced, at load 8-12 with half the period: 2 of 42500), and a hit makes a
    run differ from its repetition. Hence 0 by default (offline closed loops, sim time: results
    must not depend on the host's load); the controller node sets it in real time only, from
    its ``solver_time_budget`` parameter (the whole period: a later solve is useless)."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Further OSQP settings passed through verbatim."""

    @property
    def solver_time_limit(self) -> float:
        """The OSQP time limit in force [s] (0 = none)."""
        return self.time_limit if self.time_limit > 0 else self.time_budget * self.dt

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MPCSettings:
        """Settings from a mapping; unknown keys raise ValueError naming them."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown MPC settings {sorted(unknown)}")
        kw: dict[str, Any] = {}
        for k, v in d.items():
            if isinstance(v, list):
                v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
            kw[k] = v
        s = cls(**kw)
        s.validate()
        return s

    def validate(self) -> None:
        """Raise ValueError on inconsistent settings."""
        if not (self.dt > 0):
            raise ValueError(f"dt must be > 0, got {self.dt}")
        if not (1 <= self.n1 <= self.n2):
            raise ValueError(f"need 1 <= n1 <= n2, got n1={self.n1}, n2={self.n2}")
        if not (1 <= self.nc <= self.n2):
            raise ValueError(f"need 1 <= nc <= n2, got nc={self.nc}")
        if not (self.time_limit >= 0.0 and 0.0 <= self.time_budget <= 1.0):
            raise ValueError(f"need time_limit >= 0 and 0 <= time_budget <= 1, got "
                             f"{self.time_limit}, {self.time_budget}")
        if self.epsilon <= 0 or self.xi <= 0:
            raise ValueError("epsilon and xi must be > 0")
        for name in ("u_min", "u_max", "y_min", "y_max", "output_weights", "input_weights"):
            if len(getattr(self, name)) != 2:
                raise ValueError(f"{name} must have 2 entries")
        if np.any(np.asarray(self.u_min) >= np.asarray(self.u_max)):
            raise ValueError("u_min must be < u_max")
        if np.any(np.asarray(self.y_min) >= np.asarray(self.y_max)):
            raise ValueError("y_min must be < y_max")
        if self.reference not in ("preview", "hold"):
            raise ValueError(f"reference must be 'preview' or 'hold', got {self.reference!r}")
        tails = (self.tail, self.tail) if isinstance(self.tail, str) else tuple(self.tail)
        if len(tails) != 2 or any(t not in ("hold", "ramp") for t in tails):
            raise ValueError(f"tail must be 'hold', 'ramp' or a pair of them, got {self.tail!r}")
        if "ramp" in tails and self.move_steps:
            raise ValueError("tail 'ramp' and move_steps cannot be combined")
        if self.move_steps:
            ms = list(self.move_steps)
            increasing = all(b > a for a, b in zip(ms, ms[1:], strict=False))
            if len(ms) != self.nc or ms[0] != 0 or not increasing or ms[-1] >= self.n2:
                raise ValueError(f"move_steps must be Nc={self.nc} increasing samples starting "
                                 f"at 0 and below n2={self.n2}, got {ms}")
        for name in ("scale_u", "scale_y"):
            r = np.asarray(getattr(self, name), dtype=float)
            if r.shape != (2, 2) or np.any(r[:, 1] <= r[:, 0]):
                raise ValueError(f"{name} must be [[lo, hi], [lo, hi]] with hi > lo")


@dataclass
class AffineModel:
    """One step's prediction model (see the module docstring), physical units.

    Attributes
    ----------
    A, B, C : arrays (nx, nx), (nx, nu), (ny, nx)
        LPV matrices at the linearisation point, eqs. (22)-(24).
    c : array (nx,)
        One-step state increment of the free response, ``x_1 - x_0`` (+ state disturbance).
    y1 : array (ny,)
        Output at the one-step prediction, ``g(x_1)`` (+ output disturbance).
    u_prev : array (nu,)
        Input applied over the last period, the linearisation input.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    c: np.ndarray
    y1: np.ndarray
    u_prev: np.ndarray


def _cs_blocks(A: np.ndarray, C: np.ndarray, n2: int) -> np.ndarray:
    """``C S_k`` for k = 1 .. n2, ``S_k = I + A + ... + A^{k-1}``: (n2, ny, nx).

    The powers A^0 .. A^(n2-1) by doubling (batched matmuls: [A^0..A^(m-1)] @ A^m gives
    [A^m..A^(2m-1)]), then one cumulative sum: log2(n2) numpy calls instead of n2.
    """
    nx = A.shape[0]
    P = np.empty((n2, nx, nx))
    P[0] = np.eye(nx)
    m = 1
    Am = A
    while m < n2:
        k = min(m, n2 - m)
        np.matmul(P[:k], Am, out=P[m : m + k])
        m += k
        if m < n2:  # only after a full doubling (k == old m): Am = A^m
            Am = Am @ Am
    return C @ P.cumsum(axis=0)


def prediction_matrices(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, c: np.ndarray, n2: int, nc: int
) -> tuple[np.ndarray, np.ndarray]:
    """Condensed step-response blocks and free response, vectorised.

    Returns
    -------
    CSB : (n2 + 1, ny, nu) array
        ``C S_k B`` for k = 1 .. n2 in rows 0 .. n2-1, and a zero block in row n2 (used for the
        structurally zero blocks of G).
    free : (n2, ny) array
        ``C (S_j - I) c`` for j = 1 .. n2.
    """
    CS = _cs_blocks(A, C, n2)
    csb = np.zeros((n2 + 1, C.shape[0], B.shape[1]))
    np.matmul(CS, B, out=csb[:n2])
    return csb, CS @ c - C @ c


@dataclass
class QPResult:
    """Outcome of one QP solve."""

    ok: bool
    du: np.ndarray
    """Input moves (nc, nu) in physical units."""
    u_plan: np.ndarray
    """Planned inputs at samples 0 .. last move step (nc rows without move blocking),
    physical units."""
    y_pred: np.ndarray
    """Predicted outputs (n2, ny) at j = 1 .. n2, physical units."""
    slack: np.ndarray
    """Output-limit slacks (ny,), scaled units."""
    status: str
    iterations: int
    solve_s: float
    time_limited: bool = False
    """The solve was stopped by the OSQP time limit (then ``ok`` is False)."""


class CondensedQP:
    """The condensed QP of eq. (16) on an OSQP instance that is set up once.

    Parameters
    ----------
    settings : MPCSettings
    nx : int
        State dimension of the prediction models to be passed (3 for the RBF-LPV model).
    """

    def __init__(self, settings: MPCSettings, nx: int = 3) -> None:
        settings.validate()
        self.s = s = settings
        self.nx, self.nu, self.ny = nx, 2, 2
        nu, ny, n2, nc = self.nu, self.ny, s.n2, s.nc
        self.nv = nc * nu + 2 * ny  # decision variables
        self.nr = n2 * ny  # predicted outputs
        su = np.asarray(s.scale_u, dtype=float)
        sy = np.asarray(s.scale_y, dtype=float)
        self._ku = 2.0 / (su[:, 1] - su[:, 0])  # scaled per physical, inputs
        self._ky = 2.0 / (sy[:, 1] - sy[:, 0])  # scaled per physical, outputs
        self._oy = -1.0 - sy[:, 0] * self._ky  # offset of the output scaling
        self._ku_rep = np.tile(self._ku, nc)
        self._umin = np.asarray(s.u_min, dtype=float)
        self._umax = np.asarray(s.u_max, dtype=float)
        ymin_s = np.asarray(s.y_min) * self._ky + self._oy
        ymax_s = np.asarray(s.y_max) * self._ky + self._oy
        self._ymin_s = np.tile(ymin_s, n2)
        self._ymax_s = np.tile(ymax_s, n2)
        # tracking weight per predicted output (zero before N1)
        w = np.tile(np.asarray(s.output_weights, dtype=float), (n2, 1))
        w[: s.n1 - 1] = 0.0
        self._w = s.epsilon * w.reshape(-1)
        self._w2 = 2.0 * self._w  # OSQP: 1/2 z'Pz, so P and q carry the factor 2
        self._w2k = self._w2.copy()  # this step's (relative thrust error: per step)
        if s.thrust_error not in ("absolute", "relative"):
            raise ValueError(f"thrust_error must be 'absolute' or 'relative', got "
                             f"{s.thrust_error!r}")
        self._relative = s.thrust_error == "relative"
        self._t_norm = 0.5 * (sy[0, 1] - sy[0, 0])
        # index map G block (j, m) -> CSB row j - m - 1 (or the zero row n2 when m >= j)
        j = np.arange(1, n2 + 1)[:, None]
        m = np.asarray(s.move_steps if s.move_steps else range(nc), dtype=int)[None, :]
        self._gidx = np.where(m < j, j - m - 1, n2)
        steps = m[0]
        # per-sample inputs of a plan: u_j = u_{-1} + sum_m M[j, m] Delta u_m
        tails = (s.tail, s.tail) if isinstance(s.tail, str) else tuple(s.tail)
        self._ramp = "ramp" in tails
        if self._ramp:
            i = np.arange(n2)[:, None]
            hold = (np.arange(nc)[None, :] <= i).astype(float)
            ramp = hold.copy()
            ramp[:, nc - 1] = np.maximum(0.0, i[:, 0] - nc + 2)  # the last move repeats
            Mb = np.stack([ramp if t == "ramp" else hold for t in tails])  # (nu, n2, nc)
            # G[j, :, m, b] = sum_k H_k[:, b] Mb[b, j-1-k, m], H_k = C A^k B (impulse resp.)
            W = np.zeros((nu, n2, nc, n2))
            for jj in range(1, n2 + 1):
                for k in range(jj):
                    W[:, jj - 1, :, k] = Mb[:, jj - 1 - k]
            self._W = W
            M = Mb  # per input: u_j[b] = u_{-1}[b] + sum_m Mb[b, j, m] Delta u_m[b]
        else:
            M = (steps[None, :] <= np.arange(steps[-1] + 1)[:, None]).astype(float)
        self._blk = M
        nui = n2 * nu if self._ramp else nc * nu  # input-limit rows
        # block scaling of G: scaled output per scaled input
        self._gscale = self._ky[:, None] / self._ku[None, :]  # (ny, nu)
        # --- constant parts of the constraint matrix
        nuc = nc * nu
        m_rows = nui + self.nr + 2 * ny
        self.m = m_rows
        Ad = np.zeros((m_rows, self.nv))
        if self._ramp:  # row (j, b), column (m, b): Mb[b, j, m]
            blk = np.zeros((n2, nu, nc, nu))
            for b in range(nu):
                blk[:, b, :, b] = self._blk[b]
            Ad[:nui, :nuc] = blk.reshape(nui, nuc)
        else:
            Ad[:nui, :nuc] = np.kron(np.tril(np.ones((nc, nc))), np.eye(nu))  # scaled sums
        Ad[nui : nui + self.nr, nuc : nuc + ny] = -np.tile(np.eye(ny), (n2, 1))  # s_hi
        Ad[nui : nui + self.nr, nuc + ny :] = np.tile(np.eye(ny), (n2, 1))  # s_lo
        Ad[nui + self.nr :, nuc:] = np.eye(2 * ny)
        self._Ad = Ad
        # sparsity patterns: dense, structural zeros kept explicitly
        pat_a = sp.csc_matrix(np.ones_like(Ad))
        self._a_rows, self._a_cols = self._csc_index(pat_a)
        pat_p = sp.triu(sp.csc_matrix(np.ones((self.nv, self.nv))), format="csc")
        self._p_rows, self._p_cols = self._csc_index(pat_p)
        self._Pd = np.zeros((self.nv, self.nv))
        self._Pd[nuc:, nuc:] = 2.0 * s.slack_quadratic * np.eye(2 * ny)
        self._q = np.zeros(self.nv)
        self._q[nuc:] = s.slack_linear
        self._l = np.full(m_rows, -np.inf)
        self._u = np.full(m_rows, np.inf)
        self._l[nui + self.nr :] = 0.0
        self._xi_eye = 2.0 * s.xi * np.diag(np.tile(np.asarray(s.input_weights, float), nc))
        # a neutral problem to set up with (its values are replaced before every solve)
        self._Pd[:nuc, :nuc] = self._xi_eye
        P0 = sp.csc_matrix(
            (self._Pd[self._p_rows, self._p_cols], pat_p.indices, pat_p.indptr),
            shape=pat_p.shape,
        )
        A0 = sp.csc_matrix((Ad[self._a_rows, self._a_cols], pat_a.indices, pat_a.indptr),
                           shape=pat_a.shape)
        l0 = self._l.copy()
        u0 = self._u.copy()
        l0[:nui] = -1.0
        u0[:nui] = 1.0
        self.solver = osqp.OSQP()
        opts = dict(
            eps_abs=s.eps_abs,
            eps_rel=s.eps_rel,
            max_iter=s.max_iter,
            polishing=s.polishing,
            warm_starting=True,
            rho=s.rho,
            adaptive_rho=s.adaptive_rho,
            check_termination=s.check_termination,
            verbose=False,
        )
        if s.solver_time_limit > 0:
            opts["time_limit"] = s.solver_time_limit
        opts.update(s.extra)
        self.solver.setup(P0, self._q.copy(), A0, l0, u0, **opts)
        inf = float(self.solver.constant("OSQP_INFTY"))
        self._l[np.isinf(self._l)] = -inf
        self._u[np.isinf(self._u)] = inf
        self._ext = self._probe_extension()
        self._z_prev: np.ndarray | None = None
        self._last_abc: tuple = (None, None, None)
        # views written in place every step
        self._nuc = nuc
        self._Pd_H = self._Pd[:nuc, :nuc]
        self._Ad_G = self._Ad[nui : nui + self.nr, :nuc]
        self._q_u = self._q[:nuc]
        self._l_in = self._l[:nui].reshape(-1, nu)
        self._u_in = self._u[:nui].reshape(-1, nu)
        self._l_out = self._l[nui : nui + self.nr]
        self._u_out = self._u[nui : nui + self.nr]
        self._ulim = np.vstack((self._umin, self._umax))
        self._G = np.zeros((self.nr, nuc))
        self._free_cs = np.zeros((n2, ny, nx))
        self._csb = np.zeros((n2 + 1, ny, nu))  # last row stays zero (structural zeros of G)
        self._fail_next = 0  # test hook: number of upcoming solves to report as failed
        self.solves = 0
        """Solves attempted since construction."""
        self.time_limit_hits = 0
        """Solves stopped by the OSQP time limit since construction (not reset by reset())."""

    def _probe_extension(self) -> Any:
        """The osqp extension solver object if it has the calls we use, else None."""
        ext = getattr(self.solver, "_solver", None)
        needed = ("update_data_vec", "update_data_mat", "warm_start", "solve", "solution", "info")
        if ext is None or not all(hasattr(ext, n) for n in needed):
            return None
        return ext

    @staticmethod
    def _csc_index(m: sp.csc_matrix) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) of every stored entry of a CSC matrix, in storage order."""
        cols = np.repeat(np.arange(m.shape[1]), np.diff(m.indptr))
        return m.indices.copy(), cols

    # ---------------------------------------------------------------- per step
    def solve(self, model: AffineModel, reference: np.ndarray) -> QPResult:
        """Build this step's QP from ``model`` and solve it.

        Parameters
        ----------
        model : AffineModel
        reference : (n2, 2) array
            [thrust N, lambda] for j = 1 .. n2.

        If ``model.A``, ``B`` and ``C`` are the very objects of the previous call (a frozen
        model), G, P and A are reused and only q, l, u are updated.
        """
        s = self.s
        n2 = s.n2
        A, B, C, c = model.A, model.B, model.C, model.c
        last = self._last_abc
        same = A is last[0] and B is last[1] and C is last[2]
        if same:
            CS = self._free_cs
            G = self._G
        else:
            CS = _cs_blocks(A, C, n2)
            csb = self._csb
            np.matmul(CS, B, out=csb[:n2])
            csb[:n2] *= self._gscale  # scaled outputs per scaled input moves
            if self._ramp:  # impulse responses, then the move map
                H = np.diff(csb[:n2], axis=0, prepend=0.0)
                G = np.einsum("bjmk,kab->jamb", self._W, H).reshape(self.nr, self._nuc)
            else:
                G = csb[self._gidx].transpose(0, 2, 1, 3).reshape(self.nr, self._nuc)
        # scaled free response: ky (y1 + C (S_j - I) c) + oy
        yf = ((CS @ c + (model.y1 - C @ c)) * self._ky + self._oy).ravel()
        reference = np.asarray(reference, dtype=float)
        rs = (reference * self._ky + self._oy).ravel()
        if self._relative:
            f = self._t_norm / np.maximum(reference[:, 0], s.thrust_floor)
            np.multiply(self._w2[0::2], f * f, out=self._w2k[0::2])
            same = False  # the weights, hence P, change with the reference
        res = self._solve_scaled(G, yf, rs, np.asarray(model.u_prev, dtype=float),
                                 update_matrices=not same)
        if not same:
            self._G = G
            self._free_cs = CS
            self._last_abc = (A, B, C)
        return res

    def _solve_scaled(
        self, G: np.ndarray, yf: np.ndarray, rs: np.ndarray, u_prev: np.ndarray,
        update_matrices: bool = True,
    ) -> QPResult:
        nuc, nu, ny = self._nuc, self.nu, self.ny
        wG = G * self._w2k[:, None]  # 2 x the tracking weights: OSQP's cost is 1/2 z'Pz + q'z
        if update_matrices:
            H = self._Pd_H
            np.matmul(G.T, wG, out=H)
            H += self._xi_eye
            self._Ad_G[:] = G
        np.matmul(yf - rs, wG, out=self._q_u)
        lu = (self._ulim - u_prev) * self._ku  # (2, nu): move bounds, scaled
        self._l_in[:] = lu[0]
        self._u_in[:] = lu[1]
        np.subtract(self._ymax_s, yf, out=self._u_out)
        np.subtract(self._ymin_s, yf, out=self._l_out)
        Px = self._Pd[self._p_rows, self._p_cols] if update_matrices else None
        Ax = self._Ad[self._a_rows, self._a_cols] if update_matrices else None
        z0 = None
        if self._z_prev is not None:  # shifted previous plan as the primal warm start
            z0 = np.zeros(self.nv)
            z0[: nuc - nu] = self._z_prev[nu:nuc]
        z, info = self._run_osqp(Px, Ax, z0)
        self.solves += 1
        timed_out = info.status_val == _TIME_LIMIT
        if timed_out:
            self.time_limit_hits += 1
        ok = info.status_val in _OK_STATUS and z is not None and math.isfinite(z.sum())
        status = "injected failure" if self._fail_next > 0 else str(info.status)
        if self._fail_next > 0:
            self._fail_next -= 1
            ok = False
        if not ok:
            self._z_prev = None
            nan = np.full((self.s.nc, nu), np.nan)
            return QPResult(False, nan, nan, np.full((self.s.n2, ny), np.nan),
                            np.full(ny, np.nan), status, int(info.iter), float(info.run_time),
                            timed_out)
        self._z_prev = z
        zu = z[:nuc]
        du = (zu / self._ku_rep).reshape(self.s.nc, nu)
        if self._ramp:  # input at each sample 0 .. n2-1
            u_plan = u_prev + np.einsum("bjm,mb->jb", self._blk, du)
        else:  # input at each sample 0 .. last move step
            u_plan = u_prev + self._blk @ du
        y_pred = ((yf + G @ zu).reshape(self.s.n2, ny) - self._oy) / self._ky
        slack = z[nuc : nuc + ny] + z[nuc + ny :]
        return QPResult(True, du, u_plan, y_pred, slack, status, int(info.iter),
                        float(info.run_time))

    def _run_osqp(self, Px: np.ndarray | None, Ax: np.ndarray | None,
                  z0: np.ndarray | None) -> tuple[np.ndarray | None, Any]:
        """update + warm start + solve.

        osqp-python's public ``update``/``solve`` wrap the C calls in bookkeeping for its
        derivative feature (info copied into a namespace, infinities clamped, caches): ~60 us
        of the ~130 us per step here. When the extension object is reachable, call it directly
        (bounds are kept finite at +-OSQP_INFTY by this class); otherwise use the public API.
        """
        ext = self._ext
        if ext is not None:
            ext.update_data_vec(q=self._q, l=self._l, u=self._u)
            if Px is not None:
                ext.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None)
            if z0 is not None:
                ext.warm_start(z0, None)
            ext.solve()
            x = ext.solution.x
            return (None if x is None else np.array(x)), ext.info
        kw: dict[str, Any] = {"q": self._q, "l": self._l, "u": self._u}
        if Px is not None:
            kw.update(Px=Px, Ax=Ax)
        self.solver.update(**kw)
        if z0 is not None:
            self.solver.warm_start(x=z0)
        res = self.solver.solve(raise_error=False)
        return res.x, res.info

    def reset(self) -> None:
        """Forget the warm start (e.g. after a fallback or a mode change): the next solve starts
        as a freshly set-up solver's first one (OSQP's own iterate set to zero and its adapted
        rho back to the setting; otherwise OSQP, with warm starting on, would start from its
        last solution)."""
        self._z_prev = None
        self._last_abc = (None, None, None)
        ext = self._ext
        if ext is not None:
            ext.warm_start(np.zeros(self.nv), np.zeros(self.m))
            ext.update_rho(float(self.s.rho))
        else:
            self.solver.warm_start(x=np.zeros(self.nv), y=np.zeros(self.m))

    def inject_failures(self, n: int) -> None:
        """Report the next ``n`` solves as failed (for testing the fallback path)."""
        self._fail_next = int(n)
