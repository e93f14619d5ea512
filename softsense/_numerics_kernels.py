"""numba kernel behind :func:`softsense._numerics.first_order_filter` (imported lazily through
:func:`softsense._numba.kernel_module`; the numpy twin is the loop in ``_numerics``)."""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["first_order_filter_2d"]


@numba.njit(cache=True)
def first_order_filter_2d(b0, b1, c, x, z):  # pragma: no cover - compiled
    """x (T, N) float64, z (N,) float64 state (updated in place) -> y (T, N) float64."""
    T, N = x.shape
    y = np.empty((T, N))
    for n in range(T):
        for j in range(N):
            yn = b0 * x[n, j] + z[j]
            y[n, j] = yn
            z[j] = b1 * x[n, j] + c * yn
    return y
