"""Interpolated irradiance over a chamber's (or robot's) few reduced shape coordinates.

An alternative to ray casting every frame: sample the exact light model on a regular grid of
reduced coordinates once (``IrradianceTable.build``), then interpolate (``lookup``). Its error
against direct ray casting must be measured (``max_relative_error``) before it is used: it is
only as good as the reduced coordinates describe the chamber shape.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from softsense.errors import ConfigError

__all__ = ["IrradianceTable"]


@dataclass(frozen=True, eq=False)
class IrradianceTable:
    """axes : tuple of D (n_d,) float64 increasing grids (coordinate units as the sampler's);
    values : (n_1, ..., n_D, C) float64 lux; log : interpolate log(E + floor) (positive, smooth
    in shape) instead of E; floor_lux : offset of the log."""

    axes: tuple[np.ndarray, ...]
    values: np.ndarray
    log: bool = True
    floor_lux: float = 1e-3

    @staticmethod
    def build(sampler: Callable[[np.ndarray], np.ndarray], axes: Sequence[Sequence[float]], *, log: bool = True,
              floor_lux: float = 1e-3) -> "IrradianceTable":
        """Evaluate sampler(coords (D,) float64) -> (C,) lux at every grid node."""
        ax = tuple(np.asarray(a, dtype=np.float64) for a in axes)
        if not ax or any(a.ndim != 1 or len(a) < 2 or np.any(np.diff(a) <= 0) for a in ax):
            raise ConfigError("table axes must be increasing 1-D grids of at least 2 nodes")
        grid = np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1).reshape(-1, len(ax))
        vals = np.asarray([np.asarray(sampler(c), dtype=np.float64) for c in grid])
        return IrradianceTable(ax, vals.reshape(tuple(len(a) for a in ax) + (vals.shape[1],)), log, floor_lux)

    def lookup(self, coords: np.ndarray) -> np.ndarray:
        """(..., C) float64 lux at coords (..., D) (multilinear; clamped to the grid's box)."""
        from scipy.interpolate import RegularGridInterpolator

        c = np.asarray(coords, dtype=np.float64)
        if c.shape[-1] != len(self.axes):
            raise ConfigError(f"coords have {c.shape[-1]} entries, table has {len(self.axes)} axes")
        lo = np.array([a[0] for a in self.axes])
        hi = np.array([a[-1] for a in self.axes])
        c = np.clip(c, lo, hi)
        v = np.log(self.values + self.floor_lux) if self.log else self.values
        out = RegularGridInterpolator(self.axes, v, method="linear")(c.reshape(-1, len(self.axes)))
        if self.log:
            out = np.exp(out) - self.floor_lux
        return out.reshape(c.shape[:-1] + (self.values.shape[-1],))

    def max_relative_error(self, sampler: Callable[[np.ndarray], np.ndarray], coords: np.ndarray,
                           floor_lux: float = 1.0) -> float:
        """max |lookup - exact| / max(exact, floor_lux) over test coords (N, D)."""
        c = np.asarray(coords, dtype=np.float64).reshape(-1, len(self.axes))
        exact = np.asarray([sampler(x) for x in c])
        return float(np.max(np.abs(self.lookup(c) - exact) / np.maximum(np.abs(exact), floor_lux)))
