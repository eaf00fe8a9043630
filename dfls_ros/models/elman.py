"""Elman recurrent engine network (paper section 3.2, eqs. 13-14).

    a(k) = tanh(IW z(k) + LW1 a(k-1) + b1)                     eq. (13), 12 hidden units
    y(k) = LW2 a(k) + b2 [+ W z(k)]                             eq. (14)

in normalised units (``W``, parameter ``linear``, zero in the paper's eq. (14): a fixed linear
term; with ``prior='persistence'``, the default, the "no change" map of
:func:`base.persistence_prior`, so that the recurrent layer learns only the correction to
n(t+1) = n(t), lambda(t+1) = lambda(t), as in the RBF and MLP); the context layer holds
a(k-1). ``predict`` runs over a sequence of samples (rows of h in time order, 0.1 s apart)
and carries the context; ``step`` is the stateful one-sample form.

Training is back-propagation through time over the training sequence (one forward pass over
the whole sequence, gradients accumulated backwards). ``n_chunks`` > 1 splits the sequence into
that many equal contiguous chunks processed as a batch (truncated BPTT): each chunk starts from
the context the previous epoch's pass reached at its first sample, so the forward dynamics are
those of the full sequence and only the gradient is truncated at chunk boundaries. Loss: mean
squared error over the training time steps; a random ``val_fraction`` of the time steps is held
out of the loss and used for early stopping (the sequence itself is not cut).

* ``method='gd'`` - the paper setting: plain gradient descent, lr 0.01, goal 1e-4, 1000 epochs.
* ``method='adam'`` (default) - Adam, lr 0.01, at most 1000 epochs, early stopping.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from dfls_ros.models._optim import Adam, refit_output_layer, single_blas
from dfls_ros.models.base import (
    N_IN,
    N_OUT,
    EngineModel,
    check_prior,
    check_shape,
    persistence_prior,
)
from dfls_ros.models.mlp import nguyen_widrow
from dfls_ros.models.scaling import MinMaxScaler

__all__ = ["ElmanModel"]


class ElmanModel(EngineModel):
    """Elman network with a context layer, eqs. (13)-(14)."""

    kind = "elman"

    def __init__(
        self,
        in_scaler: MinMaxScaler,
        out_scaler: MinMaxScaler,
        iw: np.ndarray,
        lw1: np.ndarray,
        b1: np.ndarray,
        lw2: np.ndarray,
        b2: np.ndarray,
        linear: np.ndarray | None = None,
        meta: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(in_scaler, out_scaler, meta)
        arrays = {"iw": iw, "lw1": lw1, "b1": b1, "lw2": lw2, "b2": b2}
        if linear is not None:
            arrays["linear"] = linear
        self._set_param_arrays(arrays)

    def _param_arrays(self) -> dict[str, np.ndarray]:
        return {"iw": self.iw, "lw1": self.lw1, "b1": self.b1, "lw2": self.lw2, "b2": self.b2,
                "linear": self.linear}

    def _set_param_arrays(self, arrays: Mapping[str, np.ndarray]) -> None:
        for key in ("iw", "lw1", "b1", "lw2", "b2"):
            if key not in arrays:
                raise ValueError(f"missing parameter {key!r}")
        iw = check_shape("iw", arrays["iw"], (None, N_IN))
        nh = iw.shape[0]
        self.iw = iw
        self.lw1 = check_shape("lw1", arrays["lw1"], (nh, nh))
        self.b1 = check_shape("b1", arrays["b1"], (nh,))
        self.lw2 = check_shape("lw2", arrays["lw2"], (N_OUT, nh))
        self.b2 = check_shape("b2", arrays["b2"], (N_OUT,))
        w = arrays.get("linear")     # absent in files without the term: zero
        self.linear = (np.zeros((N_OUT, N_IN)) if w is None
                       else check_shape("linear", w, (N_OUT, N_IN)))
        self.reset_state()

    @property
    def n_hidden(self) -> int:
        return int(self.iw.shape[0])

    # ------------------------------------------------------------------ evaluation
    def reset_state(self, context: np.ndarray | None = None) -> None:
        """Set the context layer a(k-1) for :meth:`step` (default zeros)."""
        self.context = np.zeros(self.iw.shape[0]) if context is None else np.array(context)

    def _run(self, z: np.ndarray, a0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hidden states (T, H) and outputs (T, 3) over a normalised sequence z (T, 4)."""
        pre_in = z @ self.iw.T + self.b1
        a = np.empty((z.shape[0], self.iw.shape[0]))
        prev = a0
        lw1t = self.lw1.T
        for k in range(z.shape[0]):
            prev = np.tanh(pre_in[k] + prev @ lw1t)
            a[k] = prev
        return a, a @ self.lw2.T + self.b2 + z @ self.linear.T

    def _predict_norm(self, z: np.ndarray) -> np.ndarray:
        return self._run(z, np.zeros(self.iw.shape[0]))[1]

    def predict(
        self, h: np.ndarray, context: np.ndarray | None = None, return_context: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Outputs over the time sequence h ((T, 4) or one (4,) sample), physical units.

        Starts from ``context`` (default zeros); with ``return_context`` also returns the final
        context a(T-1) so that a following sequence can continue from it.
        """
        x, single = self._as_inputs(h)
        a0 = np.zeros(self.iw.shape[0]) if context is None else np.asarray(context, float)
        a, y = self._run(self.in_scaler.transform(x), a0)
        p = self.out_scaler.inverse(y)
        p = p[0] if single else p
        return (p, a[-1].copy()) if return_context else p

    def step(self, h: np.ndarray) -> np.ndarray:
        """One sample with the stored context (updated), physical units (3,)."""
        z = self.in_scaler.transform(np.asarray(h, dtype=float).reshape(N_IN))
        self.context = np.tanh(self.iw @ z + self.lw1 @ self.context + self.b1)
        return self.out_scaler.inverse(self.lw2 @ self.context + self.b2 + self.linear @ z)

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
        n_hidden: int = 12,
        method: str = "adam",
        lr: float = 0.01,
        goal: float = 1e-4,
        max_epochs: int = 1000,
        n_chunks: int = 10,
        val_fraction: float = 0.15,
        patience: int = 100,
        prior: str = "persistence",
        ridge: float | str | None = "holdout",
        seed: int = 0,
        meta: Mapping[str, Any] | None = None,
        progress: Any = None,
    ) -> ElmanModel:
        """BPTT training on a normalised time sequence z (T, 4) -> y (T, 3).

        ``prior``: 'persistence' (default; the network is trained on y - (A0 z + c0)) or
        'none' (the paper's eq. (14)). ``ridge``: as the MLP's, the output layer (LW2, b2) is
        refitted after training on the hidden states of the whole training sequence, penalty
        per output chosen on the held-out time steps ('holdout', default), by GCV ('gcv'),
        or fixed (a number); ``None``: keep the trainer's.
        """
        check_prior(prior)
        z = np.asarray(z, dtype=float)
        A0, c0 = (persistence_prior(in_scaler, out_scaler) if prior == "persistence"
                  else (np.zeros((N_OUT, N_IN)), np.zeros(N_OUT)))
        y = np.asarray(y, dtype=float) - (z @ A0.T + c0)    # the recurrent net's target
        T = z.shape[0]
        H = n_hidden
        rng = np.random.default_rng(seed)
        iw, b1 = nguyen_widrow(rng, H, N_IN)
        lw1 = rng.uniform(-0.1, 0.1, (H, H))
        lw2 = rng.uniform(-0.5, 0.5, (N_OUT, H))
        b2 = np.zeros(N_OUT)
        sizes = [H * N_IN, H * H, H, N_OUT * H, N_OUT]
        splits = np.cumsum(sizes)[:-1]

        def unpack(th):
            a_, b_, c_, d_, e_ = np.split(th, splits)
            return (a_.reshape(H, N_IN), b_.reshape(H, H), c_, d_.reshape(N_OUT, H), e_)

        theta = np.concatenate([iw.ravel(), lw1.ravel(), b1, lw2.ravel(), b2])
        # time-step masks: training loss vs held-out early-stopping loss
        use_val = method == "adam" and val_fraction > 0
        val_mask = np.zeros(T, dtype=bool)
        if use_val:
            val_mask[rng.choice(T, int(round(val_fraction * T)), replace=False)] = True
        w_tr = (~val_mask).astype(float)
        w_va = val_mask.astype(float)
        # chunk layout (B chunks of length L; the remainder goes to the last chunk's padding)
        B = max(1, min(int(n_chunks), T))
        L = -(-T // B)
        pad = B * L - T
        zp = np.vstack([z, np.zeros((pad, N_IN))]).reshape(B, L, N_IN).transpose(1, 0, 2)
        yp = np.vstack([y, np.zeros((pad, N_OUT))]).reshape(B, L, N_OUT).transpose(1, 0, 2)
        wt = np.concatenate([w_tr, np.zeros(pad)]).reshape(B, L).T        # (L, B)
        wv = np.concatenate([w_va, np.zeros(pad)]).reshape(B, L).T
        n_tr = max(1.0, w_tr.sum()) * N_OUT
        n_va = max(1.0, w_va.sum()) * N_OUT
        ctx0 = np.zeros((B, H))                 # context at each chunk start

        def epoch(th, ctx_start):
            iw_, lw1_, b1_, lw2_, b2_ = unpack(th)
            pre_in = zp @ iw_.T + b1_                           # (L, B, H)
            a = np.empty((L + 1, B, H))
            a[0] = ctx_start
            lw1t = lw1_.T
            for k in range(L):
                a[k + 1] = np.tanh(pre_in[k] + a[k] @ lw1t)
            out = a[1:] @ lw2_.T + b2_                           # (L, B, 3)
            e = out - yp
            e2 = np.sum(e * e, axis=2)
            loss_tr = float(np.sum(e2 * wt) / n_tr)
            loss_va = float(np.sum(e2 * wv) / n_va) if use_val else loss_tr
            dy = e * (2.0 * wt / n_tr)[:, :, None]               # dE/dy (L, B, 3)
            g_lw2 = np.einsum("lbk,lbh->kh", dy, a[1:])
            g_b2 = dy.sum(axis=(0, 1))
            da_out = dy @ lw2_                                   # (L, B, H)
            g_pre = np.empty((L, B, H))
            carry = np.zeros((B, H))
            for k in range(L - 1, -1, -1):
                dak = da_out[k] + carry
                gp = dak * (1.0 - a[k + 1] ** 2)
                g_pre[k] = gp
                carry = gp @ lw1_
            g_iw = np.einsum("lbh,lbd->hd", g_pre, zp)
            g_lw1 = np.einsum("lbh,lbj->hj", g_pre, a[:-1])
            g_b1 = g_pre.sum(axis=(0, 1))
            grad = np.concatenate([g_iw.ravel(), g_lw1.ravel(), g_b1, g_lw2.ravel(), g_b2])
            # next epoch's chunk starts: the context this pass reached there (chunk 0: zeros)
            nxt = np.zeros((B, H))
            nxt[1:] = a[L, :-1]
            return loss_tr, loss_va, grad, nxt

        opt = Adam(theta.size, lr=lr) if method == "adam" else None
        if method not in ("adam", "gd"):
            raise ValueError(f"unknown Elman training method {method!r} (gd | adam)")
        best_theta, best_val, best_ep, fails = theta.copy(), np.inf, 0, 0
        ep = 0
        loss_tr = np.inf
        for ep in range(1, int(max_epochs) + 1):
            loss_tr, loss_va, grad, ctx0 = epoch(theta, ctx0)
            if loss_va < best_val:
                best_val, best_theta, best_ep, fails = loss_va, theta.copy(), ep - 1, 0
            else:
                fails += 1
            if loss_tr <= goal or (use_val and fails >= patience):
                break
            theta = opt.step(theta, grad) if opt is not None else theta - lr * grad
            if progress is not None and ep % 25 == 0:
                progress(ep, max_epochs, loss_tr, loss_va)
        if not use_val:
            best_theta, best_ep = theta, ep
        iw, lw1, b1, lw2, b2 = unpack(best_theta)
        lam = None
        if ridge is not None:
            hidden = cls(in_scaler, out_scaler, iw, lw1, b1, lw2, b2)._run(z, np.zeros(H))[0]
            lw2, b2, lam = refit_output_layer(hidden, y, ridge, np.flatnonzero(val_mask))
        m = dict(meta or {})
        m["training"] = dict(
            m.get("training", {}), method=method, n_hidden=H, lr=lr, goal=goal,
            max_epochs=int(max_epochs), epochs=ep, best_epoch=best_ep, n_chunks=B,
            val_fraction=val_fraction if use_val else 0.0, final_train_mse=loss_tr,
            best_val_mse=None if not use_val else best_val, prior=prior, ridge=lam, seed=seed,
        )
        m.setdefault("seed", seed)
        return cls(in_scaler, out_scaler, iw, lw1, b1, lw2, b2 + c0, linear=A0, meta=m)
