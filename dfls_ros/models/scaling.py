"""Min-max normalisation of network signals to [-1, 1] (paper section 3.4).

All three engine networks work on normalised signals; the bounds are saved with the model so
that ``predict`` and ``jacobian`` take and return physical (SI) units.

Forward map, per channel k:   z_k = 2 (x_k - lo_k) / (hi_k - lo_k) - 1
Inverse map:                  x_k = lo_k + (z_k + 1) (hi_k - lo_k) / 2
Jacobian scale factors:       dz_k/dx_k = 2 / (hi_k - lo_k) (``scale``),
                              dx_k/dz_k = (hi_k - lo_k) / 2 (``inv_scale``).
A network Jacobian in normalised units, J_z = dz_out/dz_in, becomes
dp/dh = diag(out.inv_scale) @ J_z @ diag(in.scale) in physical units.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MinMaxScaler"]


class MinMaxScaler:
    """Affine per-channel map between physical units and [-1, 1]."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray) -> None:
        lo = np.array(lo, dtype=float).reshape(-1)
        hi = np.array(hi, dtype=float).reshape(-1)
        if lo.shape != hi.shape:
            raise ValueError(f"lo {lo.shape} and hi {hi.shape} differ in shape")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("scaler bounds must be finite")
        if np.any(hi <= lo):
            raise ValueError(f"scaler needs hi > lo on every channel: lo={lo}, hi={hi}")
        self.lo = lo
        self.hi = hi
        #: dz/dx per channel [1/unit]
        self.scale = 2.0 / (hi - lo)
        #: dx/dz per channel [unit]
        self.inv_scale = 0.5 * (hi - lo)
        # z = x * scale + offset
        self.offset = -1.0 - lo * self.scale

    @classmethod
    def fit(cls, x: np.ndarray, margin: float = 0.0) -> MinMaxScaler:
        """Bounds from the data's per-column min/max, widened by ``margin`` x range each side.

        A constant column gets a unit-width range around its value so the map stays invertible.
        """
        x = np.asarray(x, dtype=float)
        if x.ndim != 2 or x.shape[0] < 1:
            raise ValueError("fit needs a 2-D array (N, channels) with N >= 1")
        lo = x.min(axis=0)
        hi = x.max(axis=0)
        span = hi - lo
        flat = span <= 1e-12 * np.maximum(1.0, np.abs(hi))
        lo = np.where(flat, lo - 0.5, lo - margin * span)
        hi = np.where(flat, hi + 0.5, hi + margin * span)
        return cls(lo, hi)

    @property
    def n(self) -> int:
        """Number of channels."""
        return int(self.lo.size)

    def transform(self, x: np.ndarray) -> np.ndarray:
        """Physical -> normalised [-1, 1] (same shape as ``x``; last axis = channels)."""
        return np.asarray(x, dtype=float) * self.scale + self.offset

    def inverse(self, z: np.ndarray) -> np.ndarray:
        """Normalised -> physical units."""
        return self.lo + (np.asarray(z, dtype=float) + 1.0) * self.inv_scale

    def to_arrays(self, prefix: str) -> dict[str, np.ndarray]:
        """Arrays for an .npz file: ``{prefix}_lo``, ``{prefix}_hi``."""
        return {f"{prefix}_lo": self.lo.copy(), f"{prefix}_hi": self.hi.copy()}

    @classmethod
    def from_arrays(cls, arrays: dict, prefix: str) -> MinMaxScaler:
        """Inverse of :meth:`to_arrays` (raises KeyError / ValueError on bad content)."""
        return cls(arrays[f"{prefix}_lo"], arrays[f"{prefix}_hi"])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MinMaxScaler):
            return NotImplemented
        return bool(np.array_equal(self.lo, other.lo) and np.array_equal(self.hi, other.hi))

    def __repr__(self) -> str:
        return f"MinMaxScaler(lo={self.lo.tolist()}, hi={self.hi.tolist()})"
