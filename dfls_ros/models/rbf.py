"""Gaussian RBF engine network and its associated Jacobian network (paper eqs. 15, 15.1-15.4).

Network (in normalised units z = in_scaler(h), y = out_scaler(p)):

    phi_j(z) = exp(-||z - c_j||^2 / s_j^2)                        eq. (15.1)/(15.2)
    y(z)     = LW phi(z) [+ b] [+ W z]                              eq. (15) (+ optional terms)

The paper's eq. (15) is the pure ``LW phi``. The optional output bias ``b`` and linear term
``W z`` (``output_terms`` = 'none' | 'bias' | 'linear') keep the model linear in its output
parameters, so the associated network stays exact: with ``W`` the Jacobian just gains the
constant ``W``. They are there because the engine's one-step map is close to affine in n and
lambda (n(t+1) ~ n(t)); 25 Gaussians spent on reproducing a near-identity map leave less for the
nonlinearity (see docs/models_report.md for the measured effect).

Associated network, eqs. (15.3)-(15.4), in normalised units:

    dy/dz = sum_j LW[:, j] phi_j(z) (-2 / s_j^2) (z - c_j)^T [+ W]

and in physical units (chain rule through the scaling, see scaling.py):

    dp/dh = diag(dp/dy) (dy/dz) diag(dz/dh).

Training (section 3.3): centres by k-means on the training inputs, radii by the r-nearest-
neighbour heuristic, output weights by linear least squares, then optional joint refinement of
centres, radii and weights by Levenberg-Marquardt with early stopping on a held-out part of the
training set, and a final least-squares refit of the output weights on all training samples.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from dfls_ros.models._optim import (
    RIDGE_GRID,
    gcv_ridge,
    levenberg_marquardt,
    ridge_lstsq,
    single_blas,
)
from dfls_ros.models.base import N_IN, N_OUT, EngineModel, check_shape, persistence_prior
from dfls_ros.models.scaling import MinMaxScaler

__all__ = ["RBFModel", "kmeans", "rnn_radii"]

OUTPUT_TERMS = ("none", "bias", "linear")


def kmeans(
    x: np.ndarray, k: int, rng: np.random.Generator, n_init: int = 4, max_iter: int = 200
) -> np.ndarray:
    """k-means++ seeded Lloyd clustering; best of ``n_init`` runs, (k, d) centres."""
    x = np.asarray(x, dtype=float)
    n = x.shape[0]
    if k > n:
        raise ValueError(f"cannot place {k} centres on {n} samples")
    best, best_inertia = None, np.inf
    for _ in range(n_init):
        c = np.empty((k, x.shape[1]))
        c[0] = x[rng.integers(n)]
        d2 = np.sum((x - c[0]) ** 2, axis=1)
        for j in range(1, k):
            prob = d2 / d2.sum() if d2.sum() > 0 else np.full(n, 1.0 / n)
            c[j] = x[rng.choice(n, p=prob)]
            d2 = np.minimum(d2, np.sum((x - c[j]) ** 2, axis=1))
        labels = None
        for _ in range(max_iter):
            dist = np.sum((x[:, None, :] - c[None, :, :]) ** 2, axis=2)
            new = np.argmin(dist, axis=1)
            if labels is not None and np.array_equal(new, labels):
                break
            labels = new
            for j in range(k):
                members = x[labels == j]
                if members.shape[0]:
                    c[j] = members.mean(axis=0)
                else:  # empty cluster: move it to the worst-served sample
                    c[j] = x[np.argmax(np.min(dist, axis=1))]
        inertia = float(np.sum(np.min(np.sum((x[:, None] - c[None]) ** 2, axis=2), axis=1)))
        if inertia < best_inertia:
            best, best_inertia = c.copy(), inertia
    assert best is not None
    return best


def rnn_radii(centres: np.ndarray, r: int = 2) -> np.ndarray:
    """r-nearest-neighbour radii: s_j = sqrt(mean squared distance to the r nearest centres)."""
    d2 = np.sum((centres[:, None, :] - centres[None, :, :]) ** 2, axis=2)
    np.fill_diagonal(d2, np.inf)
    r = max(1, min(r, centres.shape[0] - 1))
    nearest = np.sort(d2, axis=1)[:, :r]
    s = np.sqrt(nearest.mean(axis=1))
    return np.maximum(s, 1e-3)


class RBFModel(EngineModel):
    """Gaussian RBF network h -> p, analytic Jacobian, LPV matrices (eqs. 15-15.4, 22-23)."""

    kind = "rbf"

    def __init__(
        self,
        in_scaler: MinMaxScaler,
        out_scaler: MinMaxScaler,
        centres: np.ndarray,
        radii: np.ndarray,
        weights: np.ndarray,
        bias: np.ndarray | None = None,
        linear: np.ndarray | None = None,
        meta: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(in_scaler, out_scaler, meta)
        arrays = {"centres": centres, "radii": radii, "weights": weights}
        if bias is not None:
            arrays["bias"] = bias
        if linear is not None:
            arrays["linear"] = linear
        self._set_param_arrays(arrays)

    # ------------------------------------------------------------------ parameters
    def _param_arrays(self) -> dict[str, np.ndarray]:
        return {
            "centres": self.centres,
            "radii": self.radii,
            "weights": self.weights,
            "bias": self.bias,
            "linear": self.linear,
        }

    def _set_param_arrays(self, arrays: Mapping[str, np.ndarray]) -> None:
        for key in ("centres", "radii", "weights"):
            if key not in arrays:
                raise ValueError(f"missing parameter {key!r}")
        c = check_shape("centres", arrays["centres"], (None, N_IN))
        n_c = c.shape[0]
        if n_c < 1:
            raise ValueError("an RBF network needs at least one centre")
        s = check_shape("radii", arrays["radii"], (n_c,))
        if np.any(s <= 0):
            raise ValueError("RBF radii must be positive")
        lw = check_shape("weights", arrays["weights"], (N_OUT, n_c))
        b = arrays.get("bias")
        b = np.zeros(N_OUT) if b is None else check_shape("bias", b, (N_OUT,))
        w = arrays.get("linear")
        w = np.zeros((N_OUT, N_IN)) if w is None else check_shape("linear", w, (N_OUT, N_IN))
        self.centres, self.radii, self.weights, self.bias, self.linear = c, s, lw, b, w
        self._precompute()

    def _precompute(self) -> None:
        """Fold the scaling into physical-unit constants for the fast paths."""
        ins, outs = self.in_scaler, self.out_scaler
        self._neg_inv_s2 = -1.0 / self.radii**2                       # (J,)
        self._in_scale = ins.scale.copy()                              # dz/dh (4,)
        self._in_offset = ins.offset.copy()
        oi = outs.inv_scale                                            # dp/dy (3,)
        self._lw_p = oi[:, None] * self.weights                        # (3, J)
        self._jac_p = self._lw_p * (2.0 * self._neg_inv_s2)[None, :]    # (3, J): LW (-2/s^2)
        # p = LWp phi + Wp h + bp with Wp = diag(oi) W diag(dz/dh)
        self._lin_p = oi[:, None] * self.linear * ins.scale[None, :]   # (3, 4)
        self._bias_p = outs.lo + oi * (self.bias + 1.0 + self.linear @ ins.offset)
        self._centres_c = np.ascontiguousarray(self.centres)

    @property
    def n_centres(self) -> int:
        return int(self.centres.shape[0])

    @property
    def output_terms(self) -> str:
        if np.any(self.linear != 0.0):
            return "linear"
        return "bias" if np.any(self.bias != 0.0) else "none"

    # ------------------------------------------------------------------ evaluation
    def basis(self, z: np.ndarray) -> np.ndarray:
        """phi (N, J) for normalised inputs z (N, 4), eq. (15.1)."""
        d2 = np.sum((z[:, None, :] - self.centres[None, :, :]) ** 2, axis=2)
        return np.exp(d2 * self._neg_inv_s2[None, :])

    def _predict_norm(self, z: np.ndarray) -> np.ndarray:
        return self.basis(z) @ self.weights.T + self.bias + z @ self.linear.T

    def predict(self, h: np.ndarray) -> np.ndarray:
        """p (3,) or (N, 3) in physical units for h (4,) or (N, 4), eq. (15)."""
        x, single = self._as_inputs(h)
        z = x * self._in_scale + self._in_offset
        phi = self.basis(z)
        p = phi @ self._lw_p.T + x @ self._lin_p.T + self._bias_p
        return p[0] if single else p

    def jacobian_normalised(self, z: np.ndarray) -> np.ndarray:
        """dy/dz (N, 3, 4) in normalised units, eqs. (15.3)-(15.4)."""
        d = z[:, None, :] - self.centres[None, :, :]                       # (N, J, 4)
        phi = np.exp(np.sum(d * d, axis=2) * self._neg_inv_s2[None, :])     # (N, J)
        big_phi = (phi * (2.0 * self._neg_inv_s2)[None, :])[:, :, None] * d  # Phi_j rows
        return np.einsum("kj,njd->nkd", self.weights, big_phi) + self.linear[None]

    def jacobian(self, h: np.ndarray) -> np.ndarray:
        """dp/dh in physical units: (3, 4) for h (4,), (N, 3, 4) for (N, 4).

        Rows [Q_eng(t+1), n(t+1), lambda(t+1)], columns [TPS, m_fi, n(t), lambda(t)];
        units e.g. N.m/% , N.m/(kg/s), (rad/s)/(rad/s), ...
        """
        x, single = self._as_inputs(h)
        z = x * self._in_scale + self._in_offset
        d = z[:, None, :] - self.centres[None, :, :]
        phi = np.exp(np.sum(d * d, axis=2) * self._neg_inv_s2[None, :])
        jz = np.einsum("kj,nj,njd->nkd", self._jac_p, phi, d)   # dp/dz
        jac = jz * self._in_scale[None, None, :] + self._lin_p[None]
        return jac[0] if single else jac

    def predict_and_jacobian(self, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fast path for one point: (p (3,), dp/dh (3, 4)), physical units.

        All scaling is folded into constants at load time; about a dozen small numpy calls.
        """
        z = h * self._in_scale
        z += self._in_offset
        d = z - self._centres_c                       # (J, 4)
        phi = np.exp(np.einsum("ij,ij->i", d, d) * self._neg_inv_s2)
        p = self._lw_p @ phi
        p += self._lin_p @ h
        p += self._bias_p
        jac = (self._jac_p * phi) @ d
        jac *= self._in_scale
        jac += self._lin_p
        return p, jac

    def lpv_matrices(self, h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, p) of the LPV model at h, eqs. (22)-(23), physical units.

        State x = [Q_eng, n, lambda], input u = [TPS %, m_fi kg/s].
        A = dx(t+1)/dx(t) (3, 3) with a zero first column (Q_eng(t) is not a network input);
        A[:, 1:] = dp/d[n, lambda]; B = dx(t+1)/du(t) = dp/d[TPS, m_fi] (3, 2);
        p = x(t+1) predicted by the RBF network. For h of shape (N, 4): (N,3,3), (N,3,2), (N,3).
        """
        a = np.asarray(h, dtype=float)
        if a.ndim == 1:
            p, jac = self.predict_and_jacobian(self._as_inputs(a)[0][0])
            A = np.zeros((3, 3))
            A[:, 1:] = jac[:, 2:]
            return A, jac[:, :2].copy(), p
        p = self.predict(a)
        jac = self.jacobian(a)
        A = np.zeros((a.shape[0], 3, 3))
        A[:, :, 1:] = jac[:, :, 2:]
        return A, jac[:, :, :2].copy(), p

    # ------------------------------------------------------------------ training
    @classmethod
    @single_blas
    def fit(
        cls,
        z: np.ndarray,
        y: np.ndarray,
        in_scaler: MinMaxScaler,
        out_scaler: MinMaxScaler,
        *,
        n_centres: int = 25,
        r_neighbours: int = 2,
        width_scale: float | str = 1.0,
        output_terms: str = "linear",
        refine: bool = True,
        max_iter: int = 60,
        val_fraction: float = 0.15,
        ridge: float | str = "gcv",
        prior: str | None = None,
        seed: int = 0,
        meta: Mapping[str, Any] | None = None,
        progress: Any = None,
    ) -> RBFModel:
        """Train on normalised inputs z (N, 4) and (possibly noisy) normalised targets y (N, 3).

        1. centres: k-means (k-means++ seeded with ``seed``) on z;
        2. radii: r-nearest-neighbour heuristic x ``width_scale`` ('auto': the value of
           0.5..4 with the lowest held-out error of the least-squares fit; wide Gaussians fit
           well by least squares but are ill-conditioned for the joint refinement, so the
           default is the plain heuristic, 1.0);
        3. output weights: ridge-regularised linear least squares, penalty
           ``ridge * N * ||coef||^2`` on the normalised design; ``ridge='gcv'`` (default)
           picks it per output from :data:`RIDGE_GRID` by generalised cross-validation on all
           samples (Golub, Heath & Wahba 1979), 'auto' by the held-out error, a number fixes
           it;
        4. if ``refine``: Levenberg-Marquardt on centres, log-radii and output weights, early
           stopped on a random ``val_fraction`` of the training samples; then the output weights
           are refitted by least squares (same ridge) on all samples.

        ``prior='persistence'`` (default with ``output_terms='linear'``): the linear term is
        fitted as a correction to n(t+1) = n(t), lambda(t+1) = lambda(t), so the ridge shrinks
        towards "no change" rather than towards zero. The model form (and so its Jacobian) is
        unchanged: LW phi + b + W z, with the persistence map folded into W and b.
        """
        if output_terms not in OUTPUT_TERMS:
            raise ValueError(f"output_terms must be one of {OUTPUT_TERMS}")
        if prior is None:
            prior = "persistence" if output_terms == "linear" else "none"
        if prior not in ("none", "persistence"):
            raise ValueError("prior must be 'none' or 'persistence'")
        if prior == "persistence" and output_terms != "linear":
            raise ValueError("prior='persistence' needs output_terms='linear'")
        z = np.asarray(z, dtype=float)
        y = np.asarray(y, dtype=float)
        rng = np.random.default_rng(seed)
        n = z.shape[0]
        tuning = refine or width_scale == "auto" or ridge == "auto"  # holdout needed
        perm = rng.permutation(n)
        n_val = int(round(val_fraction * n)) if tuning else 0
        val_idx, tr_idx = np.sort(perm[:n_val]), np.sort(perm[n_val:])

        # persistence prior y0 = A0 z + c0 (rows n, lambda), in normalised units
        if prior == "persistence":
            A0, c0 = persistence_prior(in_scaler, out_scaler)
        else:
            A0, c0 = np.zeros((N_OUT, N_IN)), np.zeros(N_OUT)
        t = y - (z @ A0.T + c0)

        centres = kmeans(z, n_centres, rng)
        base_radii = rnn_radii(centres, r_neighbours)

        def design(zz: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
            d2 = np.sum((zz[:, None, :] - c[None, :, :]) ** 2, axis=2)
            cols = [np.exp(-d2 / s[None, :] ** 2)]
            if output_terms in ("bias", "linear"):
                cols.append(np.ones((zz.shape[0], 1)))
            if output_terms == "linear":
                cols.append(zz)
            return np.hstack(cols)

        lstsq = ridge_lstsq

        def holdout_mse(s: np.ndarray, lam: float) -> float:
            coef = lstsq(design(z[tr_idx], centres, s), t[tr_idx], lam)
            e = design(z[val_idx], centres, s) @ coef - t[val_idx]
            return float(np.mean(e * e))

        ridge_grid = RIDGE_GRID

        def gcv(s: np.ndarray) -> tuple[float, np.ndarray]:
            """(summed GCV score, ridge per output) by generalised cross-validation, per output."""
            return gcv_ridge(design(z, centres, s), t, ridge_grid)

        lam0 = 1e-6 if ridge in ("auto", "gcv") else float(ridge)
        if width_scale == "auto":
            widths = (0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0)
            if ridge == "gcv":
                ws_used = min((gcv(base_radii * ws)[0], ws) for ws in widths)[1]
            else:
                ws_used = min((holdout_mse(base_radii * ws, lam0), ws) for ws in widths)[1]
        else:
            ws_used = float(width_scale)
        radii = base_radii * ws_used
        if ridge == "gcv":
            lam = gcv(radii)[1]
        elif ridge == "auto":
            lam = np.full(N_OUT, min((holdout_mse(radii, r), r) for r in ridge_grid)[1])
        else:
            lam = np.full(N_OUT, lam0)
        coef = lstsq(design(z, centres, radii), t, lam)
        J = n_centres

        def unpack_coef(cf: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            lw = cf[:J].T
            b = cf[J] if output_terms in ("bias", "linear") else np.zeros(N_OUT)
            w = cf[J + 1:J + 1 + N_IN].T if output_terms == "linear" else np.zeros((N_OUT, N_IN))
            return lw, b, w

        lw, b, w = unpack_coef(coef)
        lm_info: dict[str, Any] = {}
        if refine:
            lw, b, w, centres, radii, lm_info = cls._refine(
                z, t, tr_idx, val_idx, centres, radii, lw, b, w, output_terms,
                max_iter=max_iter, progress=progress,
            )
            coef = lstsq(design(z, centres, radii), t, lam)
            lw, b, w = unpack_coef(coef)
        w = w + A0
        b = b + c0
        info = dict(meta or {})
        info.setdefault("training", {})
        info["training"] = dict(
            info["training"],
            n_centres=n_centres,
            r_neighbours=r_neighbours,
            width_scale=ws_used,
            output_terms=output_terms,
            prior=prior,
            refine=refine,
            val_fraction=val_fraction,
            ridge=[float(v) for v in lam],
            ridge_mode=ridge if isinstance(ridge, str) else "fixed",
            seed=seed,
            n_train=int(n),
            **lm_info,
        )
        info.setdefault("seed", seed)
        return cls(in_scaler, out_scaler, centres, radii, lw, b, w, meta=info)

    @staticmethod
    def _refine(
        z, y, tr_idx, val_idx, centres, radii, lw, b, w, output_terms, *, max_iter, progress
    ):
        """Joint LM refinement of (centres, log radii, LW, b, W) with early stopping."""
        J = centres.shape[0]
        use_b = output_terms in ("bias", "linear")
        use_w = output_terms == "linear"
        sizes = [J * N_IN, J, N_OUT * J] + ([N_OUT] if use_b else []) + (
            [N_OUT * N_IN] if use_w else []
        )
        splits = np.cumsum(sizes)[:-1]

        def pack(c, s, lw_, b_, w_):
            parts = [c.ravel(), np.log(s), lw_.ravel()]
            if use_b:
                parts.append(b_)
            if use_w:
                parts.append(w_.ravel())
            return np.concatenate(parts)

        def unpack(theta):
            parts = np.split(theta, splits)
            c = parts[0].reshape(J, N_IN)
            s = np.exp(np.clip(parts[1], -30.0, 30.0))
            lw_ = parts[2].reshape(N_OUT, J)
            b_ = parts[3] if use_b else np.zeros(N_OUT)
            w_ = parts[3 + use_b].reshape(N_OUT, N_IN) if use_w else np.zeros((N_OUT, N_IN))
            return c, s, lw_, b_, w_

        zt, yt = z[tr_idx], y[tr_idx]
        zv, yv = z[val_idx], y[val_idx]

        def forward(theta, zz):
            c, s, lw_, b_, w_ = unpack(theta)
            d = zz[:, None, :] - c[None]
            d2 = np.sum(d * d, axis=2)
            with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
                phi = np.exp(-d2 / s[None] ** 2)   # a rejected LM trial may overflow
            out = phi @ lw_.T + b_ + zz @ w_.T
            return out, (c, s, lw_, d, d2, phi)

        def residual(theta):
            return (forward(theta, zt)[0] - yt).ravel()

        def residual_jac(theta):
            out, (c, s, lw_, d, d2, phi) = forward(theta, zt)
            n = zt.shape[0]
            r = (out - yt).ravel()                      # index i*3 + k
            inv_s2 = 1.0 / s**2
            # d y_k / d c_j = LW_kj phi_ij 2 (z_i - c_j) / s_j^2
            g_c = (lw_[None, :, :, None] * (phi * 2.0 * inv_s2)[:, None, :, None]
                   * d[:, None, :, :])                  # (n, 3, J, 4)
            # d y_k / d log s_j = LW_kj phi_ij 2 d2_ij / s_j^2
            g_s = lw_[None] * (phi * 2.0 * d2 * inv_s2)[:, None, :]   # (n, 3, J)
            g_lw = np.zeros((n, N_OUT, N_OUT, J))
            for k in range(N_OUT):
                g_lw[:, k, k, :] = phi
            blocks = [g_c.reshape(n, N_OUT, -1), g_s, g_lw.reshape(n, N_OUT, -1)]
            if use_b:
                blocks.append(np.broadcast_to(np.eye(N_OUT), (n, N_OUT, N_OUT)))
            if use_w:
                g_w = np.zeros((n, N_OUT, N_OUT, N_IN))
                for k in range(N_OUT):
                    g_w[:, k, k, :] = zt
                blocks.append(g_w.reshape(n, N_OUT, -1))
            jac = np.concatenate(blocks, axis=2).reshape(n * N_OUT, -1)
            return r, jac

        def val_loss(theta):
            e = forward(theta, zv)[0] - yv
            return float(np.mean(e * e))

        cb = None
        if progress is not None:
            def cb(it, f, v):
                progress(it, max_iter, f, v)

        theta0 = pack(centres, radii, lw, b, w)
        res = levenberg_marquardt(
            theta0, residual_jac, residual, val_loss, max_iter=max_iter, max_fail=6,
            callback=cb,
        )
        c, s, lw_, b_, w_ = unpack(res.theta)
        info = {
            "lm_iterations": res.iterations,
            "lm_best_iteration": res.best_iteration,
            "lm_stop": res.stop_reason,
            "lm_val_mse_start": res.val_loss[0],
            "lm_val_mse_best": min(res.val_loss),
        }
        return lw_, b_, w_, c, s, info
