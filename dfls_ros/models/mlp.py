"""Multi-layer perceptron engine network (paper section 3.1, eqs. 10-12).

    y = LW tanh(IW z + b1) + b2 [+ W z]                       eq. (10), 26 tanh hidden units

in normalised units (z = in_scaler(h), y = out_scaler(p)). ``W`` (parameter ``linear``, zero
in the paper's eq. (10)) is a fixed linear term: with ``prior='persistence'`` (default) it is
the "no change" map n(t+1) = n(t), lambda(t+1) = lambda(t) (:func:`base.persistence_prior`,
also folded into ``b2``), and the tanh layer learns only the correction. Without it the net has
to rebuild the near-identity speed map from tanh units, and at 20 dB (let alone the paper's
5 dB) target noise leaks into it: its speed prediction was worse than "no change" (issue 10).
Two trainers:

* ``method='gd'`` - the paper setting: full-batch back-propagation gradient descent on the mean
  squared error E (over all samples and outputs), W <- W - alpha dE/dW, b <- b - beta dE/db,
  eqs. (11)-(12), alpha = beta = 0.1, stop at E <= goal = 1e-4 or ``max_epochs``.
* ``method='lm'`` (default) - Levenberg-Marquardt on the same network (MATLAB's default
  ``trainlm`` for feed-forward nets), early-stopped on a random held-out 15 % of the training
  samples; the held-out samples are not otherwise used.

Initialisation: Nguyen-Widrow (as MATLAB ``initnw``), seeded.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from dfls_ros.models._optim import levenberg_marquardt, refit_output_layer, single_blas
from dfls_ros.models.base import (
    N_IN,
    N_OUT,
    EngineModel,
    check_prior,
    check_shape,
    persistence_prior,
)
from dfls_ros.models.scaling import MinMaxScaler

__all__ = ["MLPModel", "nguyen_widrow"]


def nguyen_widrow(
    rng: np.random.Generator, n_hidden: int, n_in: int
) -> tuple[np.ndarray, np.ndarray]:
    """Nguyen-Widrow initial (IW, b1) for inputs in [-1, 1]."""
    beta = 0.7 * n_hidden ** (1.0 / n_in)
    w = rng.uniform(-1.0, 1.0, (n_hidden, n_in))
    w *= beta / np.linalg.norm(w, axis=1, keepdims=True)
    b = beta * np.linspace(-1.0, 1.0, n_hidden) * np.sign(w[:, 0])
    return w, b


class MLPModel(EngineModel):
    """One-hidden-layer tanh perceptron with linear output, eq. (10)."""

    kind = "mlp"

    def __init__(
        self,
        in_scaler: MinMaxScaler,
        out_scaler: MinMaxScaler,
        iw: np.ndarray,
        b1: np.ndarray,
        lw: np.ndarray,
        b2: np.ndarray,
        linear: np.ndarray | None = None,
        meta: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(in_scaler, out_scaler, meta)
        arrays = {"iw": iw, "b1": b1, "lw": lw, "b2": b2}
        if linear is not None:
            arrays["linear"] = linear
        self._set_param_arrays(arrays)

    def _param_arrays(self) -> dict[str, np.ndarray]:
        return {"iw": self.iw, "b1": self.b1, "lw": self.lw, "b2": self.b2,
                "linear": self.linear}

    def _set_param_arrays(self, arrays: Mapping[str, np.ndarray]) -> None:
        for key in ("iw", "b1", "lw", "b2"):
            if key not in arrays:
                raise ValueError(f"missing parameter {key!r}")
        iw = check_shape("iw", arrays["iw"], (None, N_IN))
        nh = iw.shape[0]
        self.iw = iw
        self.b1 = check_shape("b1", arrays["b1"], (nh,))
        self.lw = check_shape("lw", arrays["lw"], (N_OUT, nh))
        self.b2 = check_shape("b2", arrays["b2"], (N_OUT,))
        w = arrays.get("linear")     # absent in files without the term: zero
        self.linear = (np.zeros((N_OUT, N_IN)) if w is None
                       else check_shape("linear", w, (N_OUT, N_IN)))

    @property
    def n_hidden(self) -> int:
        return int(self.iw.shape[0])

    def _predict_norm(self, z: np.ndarray) -> np.ndarray:
        return np.tanh(z @ self.iw.T + self.b1) @ self.lw.T + self.b2 + z @ self.linear.T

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
        n_hidden: int = 26,
        method: str = "lm",
        lr: float = 0.1,
        goal: float = 1e-4,
        max_epochs: int | None = None,
        val_fraction: float = 0.15,
        prior: str = "persistence",
        ridge: float | str | None = "holdout",
        seed: int = 0,
        meta: Mapping[str, Any] | None = None,
        progress: Any = None,
    ) -> MLPModel:
        """Train on normalised z (N, 4), y (N, 3); see the module docstring for the methods.

        ``max_epochs`` defaults to 1000 for 'gd' (MATLAB's default epoch limit) and 200 LM
        iterations for 'lm'. ``prior``: 'persistence' (default; the tanh layer is trained on
        y - (A0 z + c0)) or 'none' (the paper's eq. (10)). ``ridge``: after the trainer, the
        output layer (LW, b2) is refitted on all samples by ridge least squares on the hidden
        layer's outputs, the penalty per output chosen on the LM's held-out samples
        ('holdout', default; 'gcv' is optimistic here, the hidden layer having been fitted to
        the same noisy targets: on the synthetic engine at 20 dB it left the speed worse than
        "no change" for 2 of 6 data seeds, 'holdout' for none) or fixed (a number); ``None``
        keeps the trainer's output layer. With the prior, a noise-dominated output (the speed
        at 20 dB or less) is shrunk towards "no change": early stopping on one loss over all
        outputs stops where the torque is best, by then the speed row has fitted noise.
        """
        check_prior(prior)
        z = np.asarray(z, dtype=float)
        A0, c0 = (persistence_prior(in_scaler, out_scaler) if prior == "persistence"
                  else (np.zeros((N_OUT, N_IN)), np.zeros(N_OUT)))
        y = np.asarray(y, dtype=float) - (z @ A0.T + c0)    # the tanh layer's target
        rng = np.random.default_rng(seed)
        iw, b1 = nguyen_widrow(rng, n_hidden, N_IN)
        lw = rng.uniform(-0.5, 0.5, (N_OUT, n_hidden))
        b2 = np.zeros(N_OUT)
        sizes = [n_hidden * N_IN, n_hidden, N_OUT * n_hidden, N_OUT]
        splits = np.cumsum(sizes)[:-1]

        def unpack(theta):
            a, b, c, d = np.split(theta, splits)
            return a.reshape(n_hidden, N_IN), b, c.reshape(N_OUT, n_hidden), d

        theta = np.concatenate([iw.ravel(), b1, lw.ravel(), b2])
        info: dict[str, Any] = {"method": method, "n_hidden": n_hidden, "prior": prior,
                                "seed": seed}
        if method == "gd":
            epochs = 1000 if max_epochs is None else int(max_epochs)
            iw, b1, lw, b2 = unpack(theta)
            n = z.shape[0]
            mse = np.inf
            ep = 0
            for ep in range(1, epochs + 1):
                a = np.tanh(z @ iw.T + b1)
                e = a @ lw.T + b2 - y
                mse = float(np.mean(e * e))
                if mse <= goal:
                    break
                de = 2.0 * e / (n * N_OUT)                 # dE/dy
                g_lw = de.T @ a
                g_b2 = de.sum(axis=0)
                dpre = (de @ lw) * (1.0 - a * a)
                g_iw = dpre.T @ z
                g_b1 = dpre.sum(axis=0)
                iw = iw - lr * g_iw                        # eq. (11)
                lw = lw - lr * g_lw
                b1 = b1 - lr * g_b1                        # eq. (12)
                b2 = b2 - lr * g_b2
                if progress is not None and ep % 50 == 0:
                    progress(ep, epochs, mse, mse)
            info.update(lr=lr, goal=goal, max_epochs=epochs, epochs=ep, final_train_mse=mse)
        elif method == "lm":
            iters = 200 if max_epochs is None else int(max_epochs)
            n = z.shape[0]
            perm = rng.permutation(n)
            n_val = int(round(val_fraction * n))
            val_idx, tr_idx = np.sort(perm[:n_val]), np.sort(perm[n_val:])
            zt, yt, zv, yv = z[tr_idx], y[tr_idx], z[val_idx], y[val_idx]
            nt = zt.shape[0]

            def fwd(th, zz):
                iw_, b1_, lw_, b2_ = unpack(th)
                a = np.tanh(zz @ iw_.T + b1_)
                return a @ lw_.T + b2_, a, lw_

            def residual(th):
                return (fwd(th, zt)[0] - yt).ravel()

            def residual_jac(th):
                out, a, lw_ = fwd(th, zt)
                da = 1.0 - a * a                                    # (n, H)
                g_pre = lw_[None, :, :] * da[:, None, :]            # (n, 3, H) dy_k/dpre_h
                g_iw = g_pre[:, :, :, None] * zt[:, None, None, :]  # (n, 3, H, 4)
                g_lw = np.zeros((nt, N_OUT, N_OUT, n_hidden))
                for k in range(N_OUT):
                    g_lw[:, k, k, :] = a
                g_b2 = np.broadcast_to(np.eye(N_OUT), (nt, N_OUT, N_OUT))
                jac = np.concatenate(
                    [g_iw.reshape(nt, N_OUT, -1), g_pre, g_lw.reshape(nt, N_OUT, -1), g_b2],
                    axis=2,
                ).reshape(nt * N_OUT, -1)
                return (out - yt).ravel(), jac

            def val_loss(th):
                e = fwd(th, zv)[0] - yv
                return float(np.mean(e * e))

            cb = None
            if progress is not None:
                def cb(it, f, v):
                    progress(it, iters, f, v)

            res = levenberg_marquardt(
                theta, residual_jac, residual, val_loss, max_iter=iters, max_fail=8, callback=cb
            )
            iw, b1, lw, b2 = unpack(res.theta)
            info.update(
                max_iter=iters, val_fraction=val_fraction, lm_iterations=res.iterations,
                lm_best_iteration=res.best_iteration, lm_stop=res.stop_reason,
                lm_val_mse_best=min(res.val_loss),
            )
        else:
            raise ValueError(f"unknown MLP training method {method!r} (gd | lm)")
        if ridge is not None:
            lw, b2, info["ridge"] = refit_output_layer(
                np.tanh(z @ iw.T + b1), y, ridge, val_idx if method == "lm" else None)
        m = dict(meta or {})
        m["training"] = dict(m.get("training", {}), **info)
        m.setdefault("seed", seed)
        return cls(in_scaler, out_scaler, iw, b1, lw, b2 + c0, linear=A0, meta=m)
