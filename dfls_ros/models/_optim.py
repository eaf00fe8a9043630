"""Small numpy optimisers shared by the networks (no ROS, no autograd).

* :func:`levenberg_marquardt` - damped Gauss-Newton on a sum of squared residuals with an
  analytic residual Jacobian, early stopping on a held-out loss (as MATLAB's ``trainlm`` with
  ``max_fail``), returning the best parameters seen on the held-out set.
* :class:`Adam` - Kingma & Ba (2015) first-order update.
"""

from __future__ import annotations

import contextlib
import ctypes
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Adam", "LMResult", "blas_threads", "levenberg_marquardt", "single_blas"]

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
