"""Common model interface: save/load round trip and clear errors on bad files."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from dfls_ros.models import (
    ElmanModel,
    EngineModel,
    MinMaxScaler,
    MLPModel,
    ModelFileError,
    RBFModel,
    load_model,
)

IN_S = MinMaxScaler([5.0, 0.0011, 150.0, 0.6], [90.0, 0.0055, 700.0, 1.4])
OUT_S = MinMaxScaler([5.0, 150.0, 0.6], [60.0, 700.0, 1.4])
H = np.array([[30.0, 0.003, 400.0, 1.0], [70.0, 0.005, 600.0, 0.8], [10.0, 0.0012, 200.0, 1.3]])


def make(kind: str, seed: int = 0) -> EngineModel:
    rng = np.random.default_rng(seed)
    meta = {"seed": seed, "training": {"note": "test"}}
    if kind == "rbf":
        return RBFModel(IN_S, OUT_S, rng.uniform(-1, 1, (25, 4)), rng.uniform(0.5, 1, 25),
                        rng.normal(size=(3, 25)), rng.normal(size=3), rng.normal(size=(3, 4)),
                        meta=meta)
    if kind == "mlp":
        return MLPModel(IN_S, OUT_S, rng.normal(size=(26, 4)), rng.normal(size=26),
                        rng.normal(size=(3, 26)), rng.normal(size=3), meta=meta)
    return ElmanModel(IN_S, OUT_S, rng.normal(size=(12, 4)), 0.1 * rng.normal(size=(12, 12)),
                      rng.normal(size=12), rng.normal(size=(3, 12)), rng.normal(size=3),
                      meta=meta)


CLASSES = {"rbf": RBFModel, "mlp": MLPModel, "elman": ElmanModel}


@pytest.mark.parametrize("kind", ["rbf", "mlp", "elman"])
def test_round_trip(tmp_path: Path, kind: str) -> None:
    m = make(kind)
    path = m.save(tmp_path / f"{kind}_engine.npz")
    for loader in (CLASSES[kind].load, load_model, EngineModel.load):
        m2 = loader(path)
        assert type(m2) is type(m)
        np.testing.assert_array_equal(m2.predict(H), m.predict(H))
        for k, v in m.arrays().items():
            np.testing.assert_array_equal(m2.arrays()[k], v)
        assert m2.in_scaler == m.in_scaler and m2.out_scaler == m.out_scaler
        meta = m2.meta
        assert meta["kind"] == kind and meta["seed"] == 0 and meta["format_version"] == 1
        assert meta["input_names"] == ["tps", "fuel_flow", "engine_speed", "lambda"]
        assert meta["output_units"] == ["N.m", "rad/s", "1"]
        assert meta["training"] == {"note": "test"}
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{kind}_engine.npz"]  # no temp left


def test_single_and_batch_shapes() -> None:
    for kind in CLASSES:
        m = make(kind)
        assert m.predict(H[0]).shape == (3,)
        assert m.predict(H).shape == (3, 3)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ModelFileError, match="not found"):
        RBFModel.load(tmp_path / "nope.npz")


def test_garbage_file(tmp_path: Path) -> None:
    p = tmp_path / "rbf_engine.npz"
    p.write_bytes(b"this is not a zip file at all" * 10)
    with pytest.raises(ModelFileError, match="not a readable"):
        RBFModel.load(p)


def test_truncated_file(tmp_path: Path) -> None:
    p = make("rbf").save(tmp_path / "rbf_engine.npz")
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError):
        RBFModel.load(p)


def test_wrong_kind(tmp_path: Path) -> None:
    p = make("mlp").save(tmp_path / "mlp_engine.npz")
    with pytest.raises(ModelFileError, match="kind 'mlp', expected 'rbf'"):
        RBFModel.load(p)
    with pytest.raises(ModelFileError, match="expected 'elman'"):
        ElmanModel.load(p)


def _rewrite(path: Path, mutate) -> None:
    with np.load(path) as z:
        arrays = {k: np.array(z[k]) for k in z.files}
    mutate(arrays)
    np.savez(path, **arrays)


def test_wrong_version_and_signals(tmp_path: Path) -> None:
    p = make("rbf").save(tmp_path / "a.npz")

    def bump(a):
        meta = json.loads(str(a["meta_json"]))
        meta["format_version"] = 99
        a["meta_json"] = np.array(json.dumps(meta))

    _rewrite(p, bump)
    with pytest.raises(ModelFileError, match="version 99"):
        RBFModel.load(p)

    p = make("rbf").save(tmp_path / "b.npz")

    def rename(a):
        meta = json.loads(str(a["meta_json"]))
        meta["output_names"] = ["thrust", "engine_speed", "lambda"]
        a["meta_json"] = np.array(json.dumps(meta))

    _rewrite(p, rename)
    with pytest.raises(ModelFileError, match="signal names"):
        RBFModel.load(p)


def test_bad_parameters(tmp_path: Path) -> None:
    p = make("rbf").save(tmp_path / "a.npz")
    _rewrite(p, lambda a: a.__setitem__("param_weights", np.zeros((3, 7))))
    with pytest.raises(ModelFileError, match="weights"):
        RBFModel.load(p)
    p = make("rbf").save(tmp_path / "b.npz")

    def nan(a):
        a["param_radii"][3] = np.nan

    _rewrite(p, nan)
    with pytest.raises(ModelFileError, match="non-finite"):
        RBFModel.load(p)
    p = make("mlp").save(tmp_path / "c.npz")
    _rewrite(p, lambda a: a.pop("param_b2"))
    with pytest.raises(ModelFileError, match="b2"):
        MLPModel.load(p)
    p = make("rbf").save(tmp_path / "d.npz")
    _rewrite(p, lambda a: a.pop("meta_json"))
    with pytest.raises(ModelFileError, match="meta_json"):
        load_model(p)
    p = make("rbf").save(tmp_path / "e.npz")
    _rewrite(p, lambda a: a.__setitem__("in_hi", a["in_lo"]))
    with pytest.raises(ModelFileError, match="hi > lo"):
        RBFModel.load(p)


def test_pickled_object_rejected(tmp_path: Path) -> None:
    p = make("rbf").save(tmp_path / "a.npz")
    _rewrite(p, lambda a: a.__setitem__("param_centres", np.array([object()], dtype=object)))
    with pytest.raises(ModelFileError):
        RBFModel.load(p)


def test_not_npz_zip(tmp_path: Path) -> None:
    p = tmp_path / "x.npz"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("hello.txt", "hi")
    with pytest.raises(ModelFileError):
        load_model(p)


def test_scaler_maps() -> None:
    s = MinMaxScaler([0.0, 10.0], [2.0, 30.0])
    x = np.array([[0.0, 10.0], [2.0, 30.0], [1.0, 20.0]])
    z = s.transform(x)
    np.testing.assert_allclose(z, [[-1, -1], [1, 1], [0, 0]])
    np.testing.assert_allclose(s.inverse(z), x)
    np.testing.assert_allclose(s.scale, [1.0, 0.1])
    np.testing.assert_allclose(s.inv_scale, [1.0, 10.0])
    with pytest.raises(ValueError):
        MinMaxScaler([0.0], [0.0])
    f = MinMaxScaler.fit(np.array([[1.0, 5.0], [3.0, 5.0]]))
    assert np.all(f.hi > f.lo)
