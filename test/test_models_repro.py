"""Retraining with the committed seed reproduces the committed model files (config/models/).

Regenerates the plant data with the data settings stored in each file's metadata and retrains
with the stored trainer settings; all arrays must match to 1e-9. Full training of all three
networks takes a few seconds (data generation ~10 s), so all three are checked.
"""

from __future__ import annotations

import numpy as np
import pytest

from dfls_ros.models import ElmanModel, MLPModel, RBFModel
from dfls_ros.models.data import DataConfig, generate_dataset, plant_factory
from dfls_ros.models.train import train_network
from dfls_ros.paths import repo_root

MODEL_DIR = repo_root() / "config" / "models"
CLASSES = {"rbf": RBFModel, "mlp": MLPModel, "elman": ElmanModel}


def _data_config(meta: dict) -> DataConfig:
    raw = dict(meta["data"]["config"])
    for k, v in raw.items():
        if isinstance(v, list):
            raw[k] = tuple(v)
    return DataConfig(**raw)


@pytest.mark.timeout(300)
def test_retraining_reproduces_committed_models() -> None:
    committed = {k: cls.load(MODEL_DIR / f"{k}_engine.npz") for k, cls in CLASSES.items()}
    cfgs = {k: _data_config(m.meta) for k, m in committed.items()}
    assert len({repr(c) for c in cfgs.values()}) == 1, "models trained on different data"
    ds = generate_dataset(plant_factory, cfgs["rbf"])
    for kind, old in committed.items():
        settings = old.meta["training"]["settings"]
        new = train_network(kind, ds, int(old.meta["seed"]), settings)
        a_old, a_new = old.arrays(), new.arrays()
        assert a_old.keys() == a_new.keys()
        for key, v in a_old.items():
            np.testing.assert_allclose(a_new[key], v, rtol=0, atol=1e-9,
                                       err_msg=f"{kind}: {key}")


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
