"""The trainers' single-thread BLAS limit lands on numpy's OpenBLAS with a second one loaded.

``dfls_ros.models._optim.blas_threads`` finds numpy's OpenBLAS by its exported symbol, not by
the library path: other libraries bring their own OpenBLAS into the process. scipy's wheels do
(``scipy.libs/libscipy_openblas-*.so``, 32-bit-integer interface, ``scipy_openblas_*`` symbols
without the ``64_`` suffix of numpy's ``numpy.libs/libscipy_openblas64_-*.so``), so this runs
wherever the project's requirements are installed; CasADi (optional, benchmarks only) brings
IPOPT's, checked when it is installed.

The thread counts are read through each library's own getter, so a limit set on the wrong
library (or on none) fails; both counts start at 2 so that the limit is not trivially met.
"""

from __future__ import annotations

import ctypes
from collections.abc import Iterator

import numpy as np
import pytest

from dfls_ros.models import _optim


def _mapped(marker: str) -> list[str]:
    """Paths of mapped OpenBLAS libraries whose path contains ``marker``."""
    with open("/proc/self/maps") as fh:
        return sorted({ln.split()[-1] for ln in fh
                       if "openblas" in ln.lower() and ".so" in ln and marker in ln})


def _load_scipy() -> str:
    import scipy.linalg

    scipy.linalg.solve(np.eye(3) * 2.0, np.ones(3))
    return "scipy.libs"


def _load_casadi() -> str:
    casadi = pytest.importorskip("casadi")
    x = casadi.SX.sym("x")
    casadi.nlpsol("s", "ipopt", {"x": x, "f": (x - 1) ** 2},
                  {"print_time": False, "ipopt.print_level": 0})(x0=0)
    return "casadi"


class _Threads:
    """get/set of one OpenBLAS library's thread count by the given symbol stem."""

    def __init__(self, path: str, stem: str) -> None:
        lib = ctypes.CDLL(path)
        self.get = getattr(lib, stem.replace("set", "get"))
        self.set = getattr(lib, stem)


def _other_threads(marker: str) -> _Threads:
    for path in _mapped(marker):
        lib = ctypes.CDLL(path)
        for stem in ("scipy_openblas_set_num_threads", "openblas_set_num_threads64_",
                     "openblas_set_num_threads"):
            if hasattr(lib, stem):
                return _Threads(path, stem)
    pytest.skip(f"no OpenBLAS of {marker} mapped")


@pytest.fixture(params=["scipy", "casadi"])
def two_blas(request, monkeypatch) -> Iterator[tuple[_Threads, _Threads]]:
    """(numpy's, the other library's) thread controls, both set to 2, restored afterwards."""
    marker = {"scipy": _load_scipy, "casadi": _load_casadi}[request.param]()
    numpy_paths = _mapped("numpy.libs")
    if not numpy_paths:
        pytest.skip("numpy is not using its bundled OpenBLAS here")
    numpy_t = _Threads(numpy_paths[0], "scipy_openblas_set_num_threads64_")
    other_t = _other_threads(marker)
    assert ctypes.cast(numpy_t.get, ctypes.c_void_p).value != ctypes.cast(
        other_t.get, ctypes.c_void_p).value, "the second OpenBLAS is numpy's own"
    old = (numpy_t.get(), other_t.get())
    numpy_t.set(2)
    other_t.set(2)
    if numpy_t.get() != 2 or other_t.get() != 2:
        numpy_t.set(old[0])
        other_t.set(old[1])
        pytest.skip("OpenBLAS cannot run 2 threads here (one CPU)")
    monkeypatch.setattr(_optim, "_BLAS_FUNCS", None)     # resolve again with both loaded
    try:
        yield numpy_t, other_t
    finally:
        numpy_t.set(old[0])
        other_t.set(old[1])


def test_blas_thread_limit_reaches_numpys_openblas(two_blas) -> None:
    numpy_t, other_t = two_blas
    with _optim.blas_threads(1):
        assert numpy_t.get() == 1, "the limit did not reach numpy's OpenBLAS"
        assert other_t.get() == 2, "the limit landed on the other OpenBLAS"
    assert numpy_t.get() == 2, "numpy's thread count was not restored"


def test_trainers_run_single_threaded(two_blas) -> None:
    """RBF, MLP and Elman training run under the limit (seen from their progress callbacks)."""
    from dfls_ros.models import ElmanModel, MLPModel, RBFModel
    from dfls_ros.models.scaling import MinMaxScaler

    numpy_t, other_t = two_blas
    rng = np.random.default_rng(0)
    z = rng.uniform(-1, 1, (80, 4))
    y = np.tanh(z[:, :3] + 0.3 * z[:, 1:])
    s4, s3 = MinMaxScaler(-np.ones(4), np.ones(4)), MinMaxScaler(-np.ones(3), np.ones(3))
    seen: dict[str, set[tuple[int, int]]] = {}
    for name, fit, kw in (("rbf", RBFModel.fit, dict(n_centres=5, max_iter=3)),
                          ("mlp", MLPModel.fit, dict(n_hidden=4, max_epochs=3)),
                          ("elman", ElmanModel.fit, dict(n_hidden=3, max_epochs=25))):
        def progress(*_a, _name=name) -> None:
            seen.setdefault(_name, set()).add((numpy_t.get(), other_t.get()))

        fit(z, y, s4, s3, progress=progress, **kw)
    assert seen == {k: {(1, 2)} for k in ("rbf", "mlp", "elman")}, seen
    assert numpy_t.get() == 2
