"""Retraining from the committed seed and settings gives models that behave as the committed ones.

The committed files (config/models/) cannot be compared bit for bit with a retraining on another
machine: OpenBLAS and numpy pick their kernels (and SIMD paths of ``exp``) per CPU, and the RBF
trainer's ill-conditioned Levenberg-Marquardt steps grow ulp-level differences to ~1e-8 in the
parameters. What must reproduce is the behaviour. For every role of ``MODEL_FILES`` the plant
data are regenerated with the settings stored in the file, the network retrained with the stored
seed and trainer settings, and both models compared on

* discrete outcomes, exactly: chosen ridge (index in the GCV grid), width scale, number of
  centres, LM iterations / best iteration / stop reason, Elman epochs / best epoch;
* predictions on the data set's validation and test inputs (normalised by the output range);
* the LPV matrices A, B (RBF roles) at the operating points of the take-off profile's closed
  loop (``lpv_check.closed_loop_points``), normalised by the input / output ranges;
* the stored metrics (``mape_percent`` in the file) against the retrained model's, relative.

Tolerances (``TOL``), measured on an AMD EPYC (Zen3, AVX2) over all roles (worst: the
controller's RBF, 60 LM steps): the committed files (trained on another machine) against a
retraining here, under OpenBLAS Haswell kernels with numpy's AVX2 paths and under Sandybridge
kernels with numpy's baseline (SSE) paths; the two retrainings here against each other agree
still closer (pred 8.4e-11, LPV 2.5e-10, metrics 3.8e-10):

=============  ================  =========  ======
quantity       measured (worst)  tolerance  margin
=============  ================  =========  ======
predictions    2.4e-9            2e-7       ~85x
LPV A, B       9.7e-9            1e-6       ~100x
metrics (rel)  8.0e-9            1e-6       ~120x
=============  ================  =========  ======

A real change is far outside them (break-checked): one output weight +1e-5 (normalised) moves
the predictions by 2.5e-6 .. 5e-6 in every role and the controller's LPV matrices by 5e-6; one
LM iteration fewer moves the controller's predictions by 2.4e-3 (and its iteration counts);
another ridge, width scale, iteration count or best epoch fails the exact checks. Every role is
checked and every failure reported, not only the first.

Bit-exact comparisons remain only where both sides run on the same machine:
``test_models_learn.py::test_training_is_deterministic`` (two trainings in one process),
``test_replay.py`` (a run and its replay) and ``test_graph.py``'s sim-time repeatability (two
runs on this machine, same kernels).

Runtime (2 cores): data generation ~12 s (module fixture, shared), training ~2 s, the take-off
closed loop ~4 s; the cross-core-type check (slow) compares the retraining of this process with
one worker subprocess under another core type (it regenerates its data and retrains every
role): ~22 s more.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dfls_ros.models import RBFModel, load_model
from dfls_ros.models.base import EngineModel
from dfls_ros.models.data import DataConfig, EngineDataset, generate_dataset, plant_factory
from dfls_ros.models.trainers import (
    CONTROLLER_DATA,
    MODEL_FILES,
    evaluate,
    predict_sets,
    train_network,
)
from dfls_ros.paths import repo_root

MODEL_DIR = repo_root() / "config" / "models"
ROLES: tuple[str, ...] = tuple(MODEL_FILES)

#: Behaviour tolerances (module docstring: measured values and margins).
TOL: dict[str, float] = {"pred": 2e-7, "lpv": 1e-6, "metrics_rel": 1e-6}

#: Training outcomes that must match exactly, per network kind.
DISCRETE: dict[str, tuple[str, ...]] = {
    "rbf": ("n_centres", "width_scale", "ridge_index", "lm_iterations", "lm_best_iteration",
            "lm_stop"),
    "mlp": ("lm_iterations", "lm_best_iteration", "lm_stop"),
    "elman": ("epochs", "best_epoch"),
}

#: OpenBLAS core types for the cross-kernel check: (name, CPU flags it needs).
CORE_TYPES: tuple[tuple[str, frozenset[str]], ...] = (
    ("Haswell", frozenset({"avx2", "fma"})),
    ("Sandybridge", frozenset({"avx"})),
    ("Nehalem", frozenset({"sse4_2"})),
    ("Prescott", frozenset({"pni"})),
)


def _data_config(meta: dict) -> DataConfig:
    raw = dict(meta["data"]["config"])
    for k, v in raw.items():
        if isinstance(v, list):
            raw[k] = tuple(v)
    return DataConfig(**raw)


def committed_models() -> dict[str, EngineModel]:
    return {role: load_model(MODEL_DIR / fname) for role, (_, fname) in MODEL_FILES.items()}


def role_datasets(models: dict[str, EngineModel]) -> dict[str, EngineDataset]:
    """The data set of each role, regenerated from the settings stored in its file."""
    cfgs = {role: _data_config(m.meta) for role, m in models.items()}
    table2 = {repr(cfgs[r]) for r in ("rbf", "mlp", "elman")}
    assert len(table2) == 1, "Table-2 models trained on different data"
    cache: dict[str, EngineDataset] = {}
    out = {}
    for role in models:
        key = repr(cfgs[role])
        if key not in cache:
            cache[key] = generate_dataset(plant_factory, cfgs[role])
        out[role] = cache[key]
    return out


def retrain(old: EngineModel, ds: EngineDataset) -> EngineModel:
    """The network retrained as dfls-train does, with the file's seed and trainer settings."""
    new = train_network(old.kind, ds, int(old.meta["seed"]), old.meta["training"]["settings"],
                        role=old.meta.get("role"))
    ev = evaluate(new, ds)
    new.meta["mape_percent"] = {"validation": ev["validation"], "test": ev["test"]}
    return new


def take_off_points() -> np.ndarray:
    """Linearisation inputs h (N, 4) along the take-off profile's closed loop."""
    from dfls_ros.models.lpv_check import closed_loop_points

    return np.array([p.h for p in closed_loop_points("takeoff_preparation")])


def discrete_outcomes(m: EngineModel) -> dict[str, Any]:
    """Training outcomes that must be identical on every machine."""
    tr = m.meta["training"]
    out = {}
    for name in DISCRETE[m.kind]:
        if name == "ridge_index":   # grid _optim.RIDGE_GRID (0, 1e-9 .. 1e3): 3 per decade
            out[name] = [0 if r == 0 else 1 + round(3 * (math.log10(r) + 9)) for r in tr["ridge"]]
        else:
            out[name] = tr[name]
    return out


def behaviour(m: EngineModel, ds: EngineDataset, h_op: np.ndarray) -> dict[str, np.ndarray]:
    """Normalised predictions (validation, test) and, for RBF, LPV matrices at ``h_op``."""
    span_out = ds.out_scaler.hi - ds.out_scaler.lo
    span_in = ds.in_scaler.hi - ds.in_scaler.lo
    pv, pt = predict_sets(m, ds)
    out = {"pred_val": pv / span_out, "pred_test": pt / span_out}
    if isinstance(m, RBFModel):
        A, B, _ = m.lpv_matrices(h_op)
        out["lpv_A"] = A[:, :, 1:] * span_in[None, None, 2:] / span_out[None, :, None]
        out["lpv_B"] = B * span_in[None, None, :2] / span_out[None, :, None]
    return out


def metrics(m: EngineModel) -> np.ndarray:
    mp = m.meta["mape_percent"]
    return np.array([mp[s][k] for s in ("validation", "test") for k in ("torque", "speed", "afr")])


def disagreement(a: EngineModel, b: EngineModel, ds: EngineDataset,
                 h_op: np.ndarray) -> dict[str, float]:
    """Largest differences between two models of one role: pred, lpv, metrics_rel."""
    fa, fb = behaviour(a, ds, h_op), behaviour(b, ds, h_op)
    d = {"pred": max(float(np.max(np.abs(fa[k] - fb[k]))) for k in ("pred_val", "pred_test"))}
    if "lpv_A" in fa:
        d["lpv"] = max(float(np.max(np.abs(fa[k] - fb[k]))) for k in ("lpv_A", "lpv_B"))
    ma, mb = metrics(a), metrics(b)
    d["metrics_rel"] = float(np.max(np.abs(ma - mb) / np.abs(ma)))
    return d


def compare(a: dict[str, EngineModel], b: dict[str, EngineModel],
            datasets: dict[str, EngineDataset], h_op: np.ndarray, label: str,
            ) -> tuple[list[str], dict[str, dict[str, float]]]:
    """(failures, measured) over every role: discrete outcomes exactly, behaviour at ``TOL``."""
    failures: list[str] = []
    measured = {}
    for role in ROLES:
        da, db = discrete_outcomes(a[role]), discrete_outcomes(b[role])
        for k in da:
            if da[k] != db[k]:
                failures.append(f"{label} {role}: {k} {da[k]!r} != {db[k]!r}")
        measured[role] = disagreement(a[role], b[role], datasets[role], h_op)
        for k, v in measured[role].items():
            if not v <= TOL[k]:
                failures.append(f"{label} {role}: {k} differs by {v:.3g} (tol {TOL[k]:g})")
    return failures, measured


@pytest.fixture(scope="module")
def committed() -> dict[str, EngineModel]:
    return committed_models()


@pytest.fixture(scope="module")
def datasets(committed) -> dict[str, EngineDataset]:
    return role_datasets(committed)


@pytest.fixture(scope="module")
def h_op() -> np.ndarray:
    return take_off_points()


@pytest.fixture(scope="module")
def retrained(committed, datasets) -> dict[str, EngineModel]:
    """Every role retrained in this process (this machine's default kernels)."""
    return {role: retrain(committed[role], datasets[role]) for role in ROLES}


@pytest.mark.slow  # ~30 s of retraining: in `make test`, not in `make test-fast`
@pytest.mark.timeout(300)
def test_retraining_reproduces_committed_models(committed, retrained, datasets, h_op) -> None:
    failures, measured = compare(committed, retrained, datasets, h_op, "committed vs retrained")
    print(json.dumps(measured, indent=1))
    assert not failures, "\n".join(failures)


# ------------------------------------------------------------------ across OpenBLAS core types
def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as fh:
            for ln in fh:
                if ln.startswith("flags"):
                    return set(ln.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def _blas_info() -> dict[str, Any]:
    """Core name of numpy's OpenBLAS (``openblas_get_corename``) and numpy's SIMD level."""
    import ctypes

    from numpy._core._multiarray_umath import __cpu_features__

    info: dict[str, Any] = {"corename": None,
                            "numpy_x86_v3": bool(__cpu_features__.get("X86_V3", False))}
    with open("/proc/self/maps") as fh:
        paths = sorted({ln.split()[-1] for ln in fh if "numpy.libs" in ln and "openblas" in ln})
    for path in paths:
        lib = ctypes.CDLL(path)
        for name in ("scipy_openblas_get_corename64_", "openblas_get_corename64_",
                     "openblas_get_corename"):
            if hasattr(lib, name):
                fn = getattr(lib, name)
                fn.restype = ctypes.c_char_p
                info["corename"] = fn().decode()
                return info
    return info


def _worker(out_dir: Path) -> None:
    """Subprocess entry: retrain every role under this process's kernels, save the files."""
    t0 = time.perf_counter()
    models = committed_models()
    data = role_datasets(models)
    for role, (_, fname) in MODEL_FILES.items():
        retrain(models[role], data[role]).save(out_dir / fname)
    info = _blas_info()
    info["seconds"] = time.perf_counter() - t0
    (out_dir / "info.json").write_text(json.dumps(info))


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_retraining_agrees_across_openblas_core_types(committed, retrained, datasets, h_op,
                                                      tmp_path) -> None:
    """A retraining in a subprocess under another OpenBLAS core type than this process's (and,
    where this process uses them, without numpy's AVX2 SIMD paths) agrees with this process's
    retraining and with the committed files within ``TOL``; the worker confirms that its core
    type took effect, and the two retrainings must differ bit-wise (else nothing was shown)."""
    own = _blas_info()
    if own["corename"] is None:
        pytest.skip("numpy's OpenBLAS does not report its core type")
    flags = _cpu_flags()
    other = next((name for name, need in CORE_TYPES
                  if need <= flags and name.lower() != str(own["corename"]).lower()), None)
    if other is None:
        pytest.skip(f"no core type of {[c for c, _ in CORE_TYPES]} other than "
                    f"{own['corename']} runs on this CPU (x86-64 only)")
    env = dict(os.environ, OPENBLAS_CORETYPE=other)
    env.pop("NPY_DISABLE_CPU_FEATURES", None)
    if own["numpy_x86_v3"]:
        env["NPY_DISABLE_CPU_FEATURES"] = "X86_V3"
    out = tmp_path / other
    out.mkdir()
    log_path = tmp_path / f"{other}.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([sys.executable, __file__, "--worker", str(out)], env=env,
                                stdout=log, stderr=subprocess.STDOUT, cwd=repo_root())
        try:
            rc = proc.wait(timeout=240)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
    text = log_path.read_text(errors="replace")
    assert rc == 0, f"{other} worker failed (rc {rc}):\n{text[-3000:]}"
    info = json.loads((out / "info.json").read_text())
    assert str(info["corename"]).lower() == other.lower(), (other, info)
    if own["numpy_x86_v3"]:                  # the worker ran numpy's baseline SIMD paths
        assert info["numpy_x86_v3"] is False, info
    theirs = {role: load_model(out / fname) for role, (_, fname) in MODEL_FILES.items()}
    here = str(own["corename"])
    # the core types must have changed the arithmetic, or this proves nothing
    assert any(not np.array_equal(retrained[r].arrays()[k], v)
               for r in ROLES for k, v in theirs[r].arrays().items()), \
        f"{here} and {other} retrained bit-identical models: the kernels did not change"
    failures, measured = compare(retrained, theirs, datasets, h_op, f"{here} vs {other}")
    f, m = compare(committed, theirs, datasets, h_op, f"committed vs {other}")
    failures += f
    measured[f"committed vs {other}"] = m
    print(json.dumps({"measured": measured, "this process": own, "worker": info}, indent=1))
    assert not failures, "\n".join(failures)


def test_controller_file_is_the_controller_setting() -> None:
    """rbf_engine.npz (what config/ampc.yaml loads) is trained on CONTROLLER_DATA."""
    m = RBFModel.load(MODEL_DIR / "rbf_engine.npz")
    assert m.meta.get("role") == "controller"
    cfg = _data_config(m.meta)
    for k, v in CONTROLLER_DATA.items():
        assert getattr(cfg, k) == (tuple(v) if isinstance(v, list) else v), k
    assert m.n_centres == 25
    paper = RBFModel.load(MODEL_DIR / "rbf_paper_engine.npz")
    assert paper.meta.get("role") == "table2"
    assert _data_config(paper.meta).snr_db == 5.0 and _data_config(paper.meta).n_samples == 1000


def test_committed_rbf_interface() -> None:
    """What the controller consumes: load, predict, jacobian, lpv_matrices in SI units."""
    m = RBFModel.load(MODEL_DIR / "rbf_engine.npz")
    h = np.array([35.0, 0.003, 450.0, 1.0])
    p = m.predict(h)
    assert p.shape == (3,) and np.all(np.isfinite(p))
    assert 300.0 < p[1] < 600.0 and 0.6 < p[2] < 1.6      # speed, lambda plausible
    A, B, p2 = m.lpv_matrices(h)
    np.testing.assert_allclose(p2, p)
    assert A.shape == (3, 3) and B.shape == (3, 2) and np.all(A[:, 0] == 0)
    assert 0.5 < A[1, 1] < 1.2          # dn(t+1)/dn(t): close to, below, one at 0.1 s


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        _worker(Path(sys.argv[2]))
    else:
        sys.exit("usage: test_models_repro.py --worker OUT_DIR")
