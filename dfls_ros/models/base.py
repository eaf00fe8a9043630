"""Common interface of the engine networks (paper section 3, Fig. 4).

Signals (physical SI units at the interface, [-1, 1] inside the networks):

* input  h = [TPS(t) %, m_fi(t) kg/s, n(t) rad/s, lambda(t) -]
* output p = [Q_eng(t+1) N.m, n(t+1) rad/s, lambda(t+1) -], t+1 = t + 0.1 s.

(The paper's eqs. (10), (13)-(15) name the network input ``p`` and output ``h``; this package
follows Fig. 4 / section 4.2 instead: ``h`` is the input and ``p`` the output.)

Every model is saved as one ``.npz`` file holding only plain arrays (no pickle): the parameter
arrays, the two scalers and a JSON metadata string (kind, format version, seed, signal names and
units, training settings). :func:`load_model` / ``Model.load`` check everything and raise
:class:`ModelFileError` with a readable message on a missing, corrupt or mismatched file.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from dfls_ros.models.scaling import MinMaxScaler

__all__ = [
    "FORMAT_VERSION",
    "INPUT_NAMES",
    "INPUT_UNITS",
    "OUTPUT_NAMES",
    "OUTPUT_UNITS",
    "EngineModel",
    "ModelFileError",
    "load_model",
    "mape",
    "persistence_prior",
]

FORMAT_VERSION = 1
INPUT_NAMES: tuple[str, ...] = ("tps", "fuel_flow", "engine_speed", "lambda")
INPUT_UNITS: tuple[str, ...] = ("%", "kg/s", "rad/s", "1")
OUTPUT_NAMES: tuple[str, ...] = ("engine_torque", "engine_speed", "lambda")
OUTPUT_UNITS: tuple[str, ...] = ("N.m", "rad/s", "1")
N_IN = len(INPUT_NAMES)
N_OUT = len(OUTPUT_NAMES)

_REGISTRY: dict[str, type[EngineModel]] = {}


class ModelFileError(Exception):
    """A model file is missing, unreadable, corrupt, of another kind or of another version."""


def mape(y_true: np.ndarray, y_pred: np.ndarray) -> np.ndarray:
    """Mean absolute percentage error per output column [%]: 100 mean(|y - yhat| / |y|)."""
    y_true = np.atleast_2d(np.asarray(y_true, dtype=float))
    y_pred = np.atleast_2d(np.asarray(y_pred, dtype=float))
    return 100.0 * np.mean(np.abs(y_pred - y_true) / np.abs(y_true), axis=0)


def persistence_prior(
    in_scaler: MinMaxScaler, out_scaler: MinMaxScaler
) -> tuple[np.ndarray, np.ndarray]:
    """'No change' map y0 = A0 z + c0 in normalised units: n(t+1) = n(t), lambda(t+1) = lambda(t).

    A0 (3, 4), c0 (3,); the torque row is zero. The networks that use it (``prior=
    'persistence'``) learn the correction y - y0 and add A0 z + c0 back as an exact linear term,
    so their regularisation (ridge, early stopping) shrinks towards "no change", not towards 0.
    """
    A0 = np.zeros((N_OUT, N_IN))
    c0 = np.zeros(N_OUT)
    for out_k, in_k in ((1, 2), (2, 3)):
        # y = (x - out_lo) * out_scale - 1 with x = in_lo + (z + 1) * in_inv_scale
        A0[out_k, in_k] = in_scaler.inv_scale[in_k] * out_scaler.scale[out_k]
        c0[out_k] = (in_scaler.lo[in_k] + in_scaler.inv_scale[in_k]
                     - out_scaler.lo[out_k]) * out_scaler.scale[out_k] - 1.0
    return A0, c0


def check_prior(prior: str) -> str:
    """Validate a ``prior`` argument ('none' | 'persistence')."""
    if prior not in ("none", "persistence"):
        raise ValueError(f"prior must be 'none' or 'persistence', got {prior!r}")
    return prior


class EngineModel:
    """Base class: scaling, input checking, persistence.

    Subclasses set ``kind``, implement ``_predict_norm`` (normalised (N,4) -> (N,3)),
    ``_param_arrays`` and ``_set_param_arrays`` (which must validate shapes and raise
    ``ValueError``).
    """

    kind: ClassVar[str] = "base"

    def __init__(
        self,
        in_scaler: MinMaxScaler,
        out_scaler: MinMaxScaler,
        meta: Mapping[str, Any] | None = None,
    ) -> None:
        if in_scaler.n != N_IN or out_scaler.n != N_OUT:
            raise ValueError(
                f"scalers must have {N_IN} input / {N_OUT} output channels, "
                f"got {in_scaler.n} / {out_scaler.n}"
            )
        self.in_scaler = in_scaler
        self.out_scaler = out_scaler
        self.meta: dict[str, Any] = dict(meta or {})

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.kind != "base":
            _REGISTRY[cls.kind] = cls

    # ------------------------------------------------------------------ prediction
    @staticmethod
    def _as_inputs(h: np.ndarray) -> tuple[np.ndarray, bool]:
        """(N, 4) float array and whether the caller passed a single (4,) point."""
        a = np.asarray(h, dtype=float)
        if a.ndim == 1 and a.shape[0] == N_IN:
            return a[None, :], True
        if a.ndim == 2 and a.shape[1] == N_IN:
            return a, False
        raise ValueError(f"h must have shape (4,) or (N, 4), got {a.shape}")

    def predict(self, h: np.ndarray) -> np.ndarray:
        """p = [Q_eng(t+1), n(t+1), lambda(t+1)] for h = [TPS, m_fi, n, lambda], physical units.

        ``h`` of shape (4,) gives (3,); (N, 4) gives (N, 3).
        """
        x, single = self._as_inputs(h)
        y = self.out_scaler.inverse(self._predict_norm(self.in_scaler.transform(x)))
        return y[0] if single else y

    def _predict_norm(self, z: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    # ------------------------------------------------------------------ persistence
    def _param_arrays(self) -> dict[str, np.ndarray]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _set_param_arrays(self, arrays: Mapping[str, np.ndarray]) -> None:  # pragma: no cover
        raise NotImplementedError

    def metadata(self) -> dict[str, Any]:
        """Metadata written to the file (kind/version/signal names always current)."""
        meta = dict(self.meta)
        meta.update(
            kind=self.kind,
            format_version=FORMAT_VERSION,
            input_names=list(INPUT_NAMES),
            input_units=list(INPUT_UNITS),
            output_names=list(OUTPUT_NAMES),
            output_units=list(OUTPUT_UNITS),
        )
        return meta

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array that defines the model (parameters and scaler bounds), copied."""
        out = {f"param_{k}": np.array(v, dtype=float) for k, v in self._param_arrays().items()}
        out.update(self.in_scaler.to_arrays("in"))
        out.update(self.out_scaler.to_arrays("out"))
        return out

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the model to one ``.npz`` file (atomically: temp file + rename)."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = self.arrays()
        payload["meta_json"] = np.array(json.dumps(self.metadata(), sort_keys=True))
        fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp.npz", dir=path.parent)
        os.close(fd)
        try:
            np.savez(tmp, **payload)
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)      # mkstemp creates 0600
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> EngineModel:
        """Read a model file written by :meth:`save`.

        ``RBFModel.load`` only accepts an RBF file, etc.; ``EngineModel.load`` accepts any kind.
        Raises :class:`ModelFileError` on any problem.
        """
        meta, arrays = _read_npz(path)
        kind = meta.get("kind")
        if cls.kind != "base" and kind != cls.kind:
            raise ModelFileError(
                f"{path}: model file is of kind {kind!r}, expected {cls.kind!r}"
            )
        target = _REGISTRY.get(str(kind))
        if target is None:
            raise ModelFileError(f"{path}: unknown model kind {kind!r}")
        try:
            in_s = MinMaxScaler.from_arrays(arrays, "in")
            out_s = MinMaxScaler.from_arrays(arrays, "out")
            model = target.__new__(target)
            EngineModel.__init__(model, in_s, out_s, meta)
            params = {k[6:]: v for k, v in arrays.items() if k.startswith("param_")}
            for k, v in params.items():
                if not np.all(np.isfinite(v)):
                    raise ValueError(f"parameter {k!r} has non-finite values")
            model._set_param_arrays(params)
        except (KeyError, ValueError, TypeError) as exc:
            raise ModelFileError(f"{path}: invalid {kind} model file: {exc}") from exc
        return model


def _read_npz(path: str | os.PathLike[str]) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Metadata dict and arrays of a model file, with all format checks."""
    p = Path(path)
    if not p.is_file():
        raise ModelFileError(f"{p}: model file not found")
    try:
        with np.load(p, allow_pickle=False) as npz:
            arrays = {k: np.array(npz[k]) for k in npz.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as exc:
        raise ModelFileError(f"{p}: not a readable model .npz file ({exc})") from exc
    if "meta_json" not in arrays:
        raise ModelFileError(f"{p}: no 'meta_json' entry: not a dfls_ros model file")
    try:
        meta = json.loads(str(arrays.pop("meta_json")))
    except (ValueError, TypeError) as exc:
        raise ModelFileError(f"{p}: metadata is not valid JSON ({exc})") from exc
    if not isinstance(meta, dict):
        raise ModelFileError(f"{p}: metadata is not a JSON object")
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise ModelFileError(
            f"{p}: model file format version {version!r}, this code reads {FORMAT_VERSION}"
        )
    if (
        meta.get("input_names") != list(INPUT_NAMES)
        or meta.get("output_names") != list(OUTPUT_NAMES)
        or meta.get("input_units") != list(INPUT_UNITS)
        or meta.get("output_units") != list(OUTPUT_UNITS)
    ):
        raise ModelFileError(
            f"{p}: signal names/units {meta.get('input_names')}/{meta.get('output_names')} "
            f"do not match {list(INPUT_NAMES)} -> {list(OUTPUT_NAMES)}"
        )
    return meta, arrays


def load_model(path: str | os.PathLike[str]) -> EngineModel:
    """Load a model of any kind (dispatch on the file's ``kind``)."""
    return EngineModel.load(path)


def check_shape(name: str, a: np.ndarray, shape: tuple[int | None, ...]) -> np.ndarray:
    """Float copy of ``a`` if its shape matches ``shape`` (None = any), else ValueError."""
    arr = np.array(a, dtype=float)
    if arr.ndim != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, arr.shape, strict=True)
    ):
        raise ValueError(f"parameter {name!r} has shape {arr.shape}, expected {shape}")
    return arr
