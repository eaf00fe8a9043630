"""Small numpy optimisers shared by the networks (no ROS, no autograd).

* :func:`levenberg_marquardt` - damped Gauss-Newton on a sum of squared residuals with an
  analytic residual Jacobian, early stopping on a held-out loss (as MATLAB's ``trainlm`` with
  ``max_fail``), returning the best parameters seen on the held-out set.
* :class:`Adam` - Kingma & Ba (2015) first-order update.
* :func:`ridge_lstsq`, :func:`gcv_ridge` - ridge-regularised linear least squares for the
  output layer of a network and its penalty per output by generalised cross-validation.
"""

from __future__ import annotations

import contextlib
import ctypes
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

__all__ = ["RIDGE_GRID", "Adam", "LMResult", "blas_threads", "gcv_ridge", "levenberg_marquardt",
           "refit_output_layer", "ridge_lstsq", "single_blas"]

#: Ridge candidates of :func:`gcv_ridge`: 0 and 1e-9 .. 1e3, 3 per decade. The top must be large
#: enough for GCV to shrink a noise-dominated output (the speed at 5 dB SNR) all the way to the
#: network's prior: with the grid ending at 1 the RBF picked the top, 1.0, and its speed
#: prediction was worse than "no change" (issue 10).
RIDGE_GRID: tuple[float, ...] = (0.0, *np.logspace(-9, 3, 37).tolist())


def ridge_lstsq(G: np.ndarray, t: np.ndarray, lam: float | np.ndarray) -> np.ndarray:
    """Ridge solution (ncols, k) of G coef ~ t (n, k), penalty ``lam * n * ||coef||^2``;
    ``lam`` a scalar or one value per output column."""
    k_out = t.shape[1]
    lam_k = np.broadcast_to(np.asarray(lam, dtype=float), (k_out,))
    A = G.T @ G
    Gt = G.T @ t
    jitter = 1e-10 * np.trace(A) / A.shape[0]
    out = np.empty((G.shape[1], k_out))
    for k in range(k_out):
        Ak = A.copy()
        Ak[np.diag_indices_from(Ak)] += lam_k[k] * G.shape[0] + jitter
        out[:, k] = np.linalg.solve(Ak, Gt[:, k])
    return out


def refit_output_layer(
    a: np.ndarray, t: np.ndarray, ridge: float | str, val_idx: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """(LW (k, H), b (k,), ridge per output) of t ~ a LW^T + b: the ridge least-squares refit of
    a linear output layer on hidden outputs a (n, H), on all n samples.

    ``ridge``: a number; 'gcv' (per output, :func:`gcv_ridge`); 'holdout' (per output, the grid
    value whose fit on the samples outside ``val_idx`` has the lowest error on ``val_idx``). GCV
    trusts the hidden layer as fixed; when the hidden layer was itself fitted to the same noisy
    targets it is optimistic, and only the held-out samples judge the noise honestly.
    """
    G = np.hstack([a, np.ones((a.shape[0], 1))])
    if ridge == "gcv":
        lam = gcv_ridge(G, t)[1]
    elif ridge == "holdout":
        if val_idx is None or len(val_idx) == 0:
            raise ValueError("ridge='holdout' needs held-out samples (val_fraction > 0)")
        val = np.zeros(G.shape[0], dtype=bool)
        val[val_idx] = True
        best = np.full(t.shape[1], np.inf)
        lam = np.zeros(t.shape[1])
        for r in RIDGE_GRID:
            e = G[val] @ ridge_lstsq(G[~val], t[~val], r) - t[val]
            mse = np.mean(e * e, axis=0)
            better = mse < best
            best[better] = mse[better]
            lam[better] = r
    elif isinstance(ridge, str):
        raise ValueError(f"ridge must be 'gcv', 'holdout', a number or None, got {ridge!r}")
    else:
        lam = np.full(t.shape[1], float(ridge))
    coef = ridge_lstsq(G, t, lam)
    return coef[:-1].T.copy(), coef[-1].copy(), [float(v) for v in lam]


def gcv_ridge(
    G: np.ndarray, t: np.ndarray, grid: tuple[float, ...] = RIDGE_GRID
) -> tuple[float, np.ndarray]:
    """(summed GCV score, ridge per output column) of :func:`ridge_lstsq` on the design G (n, c)
    and targets t (n, k), by generalised cross-validation over ``grid`` (Golub, Heath & Wahba
    1979), each output on its own."""
    n = G.shape[0]
    U, sv, _ = np.linalg.svd(G, full_matrices=False)
    ut = U.T @ t                                      # (ncols, k)
    base = np.sum(t * t, axis=0) - np.sum(ut * ut, axis=0)   # outside range(G)
    best = np.full(t.shape[1], np.inf)
    lam_k = np.zeros(t.shape[1])
    for r in grid:
        f = sv**2 / (sv**2 + r * n + 1e-12 * sv[0] ** 2)
        rss = base + np.sum(((1.0 - f)[:, None] * ut) ** 2, axis=0)
        score = n * rss / (n - f.sum()) ** 2
        better = score < best
        best[better] = score[better]
        lam_k[better] = r
    return float(best.sum()), lam_k

_BLAS_FUNCS: tuple | None = None
_SET_NAMES = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
              "openblas_set_num_threads64_", "openblas_set_num_threads")


def _blas_funcs() -> tuple:
    """(get, set) thread-count functions of the OpenBLAS that numpy loaded, or (None, None).

    Other libraries may bring their own OpenBLAS into the process (CasADi does): the symbol
    decides, in the order of ``_SET_NAMES`` (numpy's wheels export the ``scipy_openblas``
    ones), not the library path, or the thread limit lands on the wrong library."""
    global _BLAS_FUNCS
    if _BLAS_FUNCS is None:
        _BLAS_FUNCS = (None, None)
        try:
            with open("/proc/self/maps") as fh:
                paths = sorted({ln.split()[-1] for ln in fh if "openblas" in ln.lower()
                                and ".so" in ln})
            libs = [ctypes.CDLL(path) for path in paths]
        except (OSError, IndexError):
            libs = []
        for name in _SET_NAMES:
            get_name = name.replace("set_", "get_")
            for lib in libs:
                if hasattr(lib, name) and hasattr(lib, get_name):
                    _BLAS_FUNCS = (getattr(lib, get_name), getattr(lib, name))
                    return _BLAS_FUNCS
    return _BLAS_FUNCS


def single_blas(fn: Callable) -> Callable:
    """Decorator: run ``fn`` under :func:`blas_threads` (1)."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with blas_threads(1):
            return fn(*args, **kwargs)

    return wrapper


@contextlib.contextmanager
def blas_threads(n: int = 1) -> Iterator[None]:
    """Limit OpenBLAS to ``n`` threads inside the block (no-op if it cannot be found).

    The networks' matrices are small (<= 3000 x 220): on a loaded 2-core machine OpenBLAS's
    worker threads make them 10x slower, and one thread also makes training bit-reproducible.
    """
    get, set_ = _blas_funcs()
    if get is None:
        yield
        return
    old = int(get())
    set_(int(n))
    try:
        yield
    finally:
        set_(old)


@dataclass
class LMResult:
    """Outcome of :func:`levenberg_marquardt`."""

    theta: np.ndarray
    iterations: int
    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    best_iteration: int = 0
    stop_reason: str = ""


def levenberg_marquardt(
    theta0: np.ndarray,
    residual_jac: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    residual: Callable[[np.ndarray], np.ndarray],
    val_loss: Callable[[np.ndarray], float] | None = None,
    *,
    max_iter: int = 100,
    mu0: float = 1e-3,
    mu_max: float = 1e10,
    max_fail: int = 8,
    ridge: float = 0.0,
    tol: float = 1e-12,
    callback: Callable[[int, float, float], None] | None = None,
) -> LMResult:
    """Minimise 0.5 ||r(theta)||^2 + 0.5 ridge ||theta||^2 by Levenberg-Marquardt.

    ``residual_jac(theta) -> (r (M,), J (M, P))``; ``residual(theta) -> r`` (cheap trial
    evaluation); ``val_loss(theta)`` is the held-out loss used for early stopping: the iteration
    with the lowest held-out loss is returned and training stops after ``max_fail`` successive
    accepted steps without improvement.
    """
    theta = np.array(theta0, dtype=float)
    n_par = theta.size
    mu = mu0
    r, J = residual_jac(theta)
    f = 0.5 * (r @ r + ridge * theta @ theta)
    best_theta = theta.copy()
    best_val = val_loss(theta) if val_loss is not None else f
    res = LMResult(theta=best_theta, iterations=0, train_loss=[f], val_loss=[best_val])
    fails = 0
    eye = np.eye(n_par)
    for it in range(1, max_iter + 1):
        g = J.T @ r + ridge * theta
        H = J.T @ J + ridge * eye
        accepted = False
        while mu <= mu_max:
            try:
                step = np.linalg.solve(H + mu * (np.diag(np.diag(H)) + 1e-9 * eye), -g)
            except np.linalg.LinAlgError:
                mu *= 10.0
                continue
            cand = theta + step
            r_c = residual(cand)
            f_c = 0.5 * (r_c @ r_c + ridge * cand @ cand)
            if np.isfinite(f_c) and f_c < f:
                accepted = True
                break
            mu *= 10.0
        res.iterations = it
        if not accepted:
            res.stop_reason = "mu_max"
            break
        rel = (f - f_c) / max(f, 1e-300)
        theta = cand
        mu = max(mu / 10.0, 1e-12)
        r, J = residual_jac(theta)
        f = 0.5 * (r @ r + ridge * theta @ theta)
        v = val_loss(theta) if val_loss is not None else f
        res.train_loss.append(f)
        res.val_loss.append(v)
        if callback is not None:
            callback(it, f, v)
        if v < best_val:
            best_val = v
            best_theta = theta.copy()
            res.best_iteration = it
            fails = 0
        else:
            fails += 1
            if fails >= max_fail:
                res.stop_reason = "max_fail"
                break
        if rel < tol:
            res.stop_reason = "tol"
            break
    else:
        res.stop_reason = "max_iter"
    res.theta = best_theta
    return res


class Adam:
    """Adam optimiser state for one flat parameter vector (Kingma & Ba 2015)."""

    def __init__(
        self, n: int, lr: float = 1e-2, beta1: float = 0.9, beta2: float = 0.999, eps: float = 1e-8
    ) -> None:
        self.lr, self.beta1, self.beta2, self.eps = lr, beta1, beta2, eps
        self.m = np.zeros(n)
        self.v = np.zeros(n)
        self.t = 0

    def step(self, theta: np.ndarray, grad: np.ndarray) -> np.ndarray:
        """Updated parameters (new array)."""
        self.t += 1
        self.m = self.beta1 * self.m + (1.0 - self.beta1) * grad
        self.v = self.beta2 * self.v + (1.0 - self.beta2) * grad * grad
        mhat = self.m / (1.0 - self.beta1**self.t)
        vhat = self.v / (1.0 - self.beta2**self.t)
        return theta - self.lr * mhat / (np.sqrt(vhat) + self.eps)
