"""Retraining with the committed seed reproduces the committed model files (config/models/).

Regenerates the plant data with the data settings stored in each file's metadata (two data
sets: the Table-2 one for rbf_paper/mlp/elman, the controller's for rbf_engine.npz) and
retrains with the stored trainer settings; all arrays must match to 1e-9. Data generation
~10 s, training a few seconds.
"""

from __future__ import annotations

import numpy as np
import pytest

from dfls_ros.models import RBFModel, load_model
from dfls_ros.models.data import DataConfig, generate_dataset, plant_factory
from dfls_ros.models.train import CONTROLLER_DATA, MODEL_FILES, train_network
from dfls_ros.paths import repo_root

MODEL_DIR = repo_root() / "config" / "models"


def _data_config(meta: dict) -> DataConfig:
    raw = dict(meta["data"]["config"])
    for k, v in raw.items():
        if isinstance(v, list):
            raw[k] = tuple(v)
    return DataConfig(**raw)


@pytest.mark.timeout(300)
def test_retraining_reproduces_committed_models() -> None:
    committed = {role: load_model(MODEL_DIR / fname) for role, (_, fname) in MODEL_FILES.items()}
    cfgs = {role: _data_config(m.meta) for role, m in committed.items()}
    table2 = {repr(cfgs[r]) for r in ("rbf", "mlp", "elman")}
    assert len(table2) == 1, "Table-2 models trained on different data"
    datasets = {}
    for role, old in committed.items():
        key = repr(cfgs[role])
        if key not in datasets:
            datasets[key] = generate_dataset(plant_factory, cfgs[role])
        settings = old.meta["training"]["settings"]
        new = train_network(old.kind, datasets[key], int(old.meta["seed"]), settings)
        a_old, a_new = old.arrays(), new.arrays()
        assert a_old.keys() == a_new.keys()
        for key_a, v in a_old.items():
            np.testing.assert_allclose(a_new[key_a], v, rtol=0, atol=1e-9,
                                       err_msg=f"{role}: {key_a}")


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
