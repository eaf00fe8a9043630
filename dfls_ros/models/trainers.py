"""The engine networks' trainers and their evaluation (paper section 3.4, Table 2).

The settings that produce the committed model files (:data:`RBF_SETTINGS`, :data:`MLP_SETTINGS`,
:data:`ELMAN_SETTINGS`), the paper's own settings (:data:`PAPER_VARIANTS`), the controller's data
set (:data:`CONTROLLER_DATA`), and :func:`train_network` / :func:`evaluate`: what ``dfls-train``
(:mod:`dfls_ros.models.train`), the study (:mod:`dfls_ros.models.study`), the benchmarks and
the reproducibility test share. No report, no CLI: those import this module, never the reverse.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from dfls_ros.models.base import EngineModel, mape
from dfls_ros.models.data import DataConfig, EngineDataset, training_noise
from dfls_ros.models.elman import ElmanModel
from dfls_ros.models.mlp import MLPModel
from dfls_ros.models.rbf import RBFModel

__all__ = [
    "CLASSES",
    "CONTROLLER_DATA",
    "DEFAULTS",
    "ELMAN_SETTINGS",
    "MLP_SETTINGS",
    "MODEL_FILES",
    "OUTPUT_LABELS",
    "PAPER_TABLE2",
    "PAPER_VARIANTS",
    "RBF_SETTINGS",
    "controller_data_config",
    "evaluate",
    "persistence",
    "predict_sets",
    "renoise",
    "train_network",
]

#: Paper Table 2, MAPE [%] on the validation data: (torque, speed, AFR).
PAPER_TABLE2: dict[str, tuple[float, float, float]] = {
    "mlp": (0.81, 1.08, 0.95),
    "rbf": (0.49, 0.20, 1.13),
    "elman": (1.44, 1.62, 1.92),
}
OUTPUT_LABELS = ("torque", "speed", "afr")

#: Default trainers (these produce the committed model files).
RBF_SETTINGS: dict[str, Any] = dict(
    n_centres=25, r_neighbours=3, width_scale=1.0, output_terms="linear", prior="persistence",
    ridge="gcv", refine=True, max_iter=60, val_fraction=0.15,
)
MLP_SETTINGS: dict[str, Any] = dict(n_hidden=26, method="lm", max_epochs=200, val_fraction=0.15,
                                    prior="persistence", ridge="holdout")
ELMAN_SETTINGS: dict[str, Any] = dict(
    n_hidden=12, method="adam", lr=0.01, goal=1e-4, max_epochs=1000, n_chunks=10,
    val_fraction=0.15, patience=100, prior="persistence", ridge="holdout",
)
#: The paper's own settings (reported beside the defaults; not saved).
PAPER_VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "rbf_eq15": ("rbf", dict(RBF_SETTINGS, output_terms="none", prior="none")),
    "mlp_paper_gd": ("mlp", dict(n_hidden=26, method="gd", lr=0.1, goal=1e-4, max_epochs=1000,
                                 prior="none", ridge=None)),
    "elman_paper_gd": ("elman", dict(n_hidden=12, method="gd", lr=0.01, goal=1e-4,
                                     max_epochs=1000, n_chunks=10, prior="none",
                                     ridge=None)),
}
#: The controller's data set (DataConfig overrides; the seed is dfls-train's --seed).
CONTROLLER_DATA: dict[str, Any] = dict(
    mode="ramps", n_samples=2000, n_train=1900, hold_s=(0.5, 4.0), tps_band=(5.0, 45.0),
    lambda_band=(0.72, 1.15), noise_on="measured", noise_std=0.005,
)
#: Model files: role -> (network kind, file name in config/models).
MODEL_FILES: dict[str, tuple[str, str]] = {
    "controller": ("rbf", "rbf_engine.npz"),
    "rbf": ("rbf", "rbf_paper_engine.npz"),
    "mlp": ("mlp", "mlp_engine.npz"),
    "elman": ("elman", "elman_engine.npz"),
}
CLASSES: dict[str, type[EngineModel]] = {"rbf": RBFModel, "mlp": MLPModel, "elman": ElmanModel}
DEFAULTS: dict[str, dict[str, Any]] = {
    "rbf": RBF_SETTINGS, "mlp": MLP_SETTINGS, "elman": ELMAN_SETTINGS,
}


def controller_data_config(seed: int = 0) -> DataConfig:
    """The controller's data set, :data:`CONTROLLER_DATA`, with the given seed."""
    return DataConfig(seed=seed, **CONTROLLER_DATA)


def train_network(
    kind: str, ds: EngineDataset, seed: int, settings: dict[str, Any] | None = None,
    progress: Any = None, role: str | None = None,
) -> EngineModel:
    """Train one network of ``kind`` on the dataset's normalised noisy training samples."""
    cls = CLASSES[kind]
    kw = dict(DEFAULTS[kind] if settings is None else settings)
    meta = {"seed": seed, "data": ds.summary(), "training": {"settings": dict(kw)}}
    if role is not None:
        meta["role"] = role
    return cls.fit(ds.z_train, ds.y_train, ds.in_scaler, ds.out_scaler, seed=seed, meta=meta,
                   progress=progress, **kw)


def predict_sets(model: EngineModel, ds: EngineDataset) -> tuple[np.ndarray, np.ndarray]:
    """Predictions on the validation samples and on the test set (after warm-up)."""
    if isinstance(model, ElmanModel):
        # validation follows the training sequence: carry the context through it (clean inputs)
        pv = model.predict(np.vstack([ds.h_train, ds.h_val]))[ds.h_train.shape[0]:]
        w = ds.config.test_warmup
        pt = np.vstack([model.predict(h)[w:] for h in ds.h_test])
    else:
        pv = model.predict(ds.h_val)
        pt = model.predict(ds.h_test_eval)
    return pv, pt


def evaluate(model: EngineModel, ds: EngineDataset) -> dict[str, Any]:
    """MAPE [%] (torque, speed, AFR) on validation and test, plus the predictions."""
    pv, pt = predict_sets(model, ds)
    span = ds.out_scaler.hi - ds.out_scaler.lo

    def nmae(p: np.ndarray, q: np.ndarray) -> dict[str, float]:
        v = 100.0 * np.mean(np.abs(q - p), axis=0) / span
        return dict(zip(OUTPUT_LABELS, v.tolist(), strict=True))

    return {
        "validation": dict(zip(OUTPUT_LABELS, mape(ds.p_val, pv).tolist(), strict=True)),
        "test": dict(zip(OUTPUT_LABELS, mape(ds.p_test_eval, pt).tolist(), strict=True)),
        "nmae_validation": nmae(ds.p_val, pv),
        "nmae_test": nmae(ds.p_test_eval, pt),
        "pred_val": pv,
        "pred_test": pt,
    }


def persistence(ds: EngineDataset) -> dict[str, Any]:
    """'No change' baseline n(t+1) = n(t), lambda(t+1) = lambda(t) (no torque prediction)."""
    out = {}
    span = ds.out_scaler.hi - ds.out_scaler.lo
    for name, h, p in (("validation", ds.h_val, ds.p_val), ("test", ds.h_test_eval,
                                                             ds.p_test_eval)):
        e = mape(p[:, 1:], h[:, 2:])
        out[name] = {"torque": None, "speed": float(e[0]), "afr": float(e[1])}
        n = 100.0 * np.mean(np.abs(p[:, 1:] - h[:, 2:]), axis=0) / span[1:]
        out[f"nmae_{name}"] = {"torque": None, "speed": float(n[0]), "afr": float(n[1])}
    return out



def renoise(ds: EngineDataset, cfg: DataConfig) -> EngineDataset:
    """The same clean data with the training-sample noise redrawn at ``cfg.snr_db``."""
    z, y, _ = training_noise(ds.h_train, ds.p_train, ds.in_scaler, ds.out_scaler, cfg)
    return replace(ds, config=cfg, z_train=z, y_train=y)

