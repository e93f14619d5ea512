"""Two small numerical routines the simulator needs at start-up, without scipy's heavy modules.

``scipy.interpolate`` and ``scipy.signal`` cost ~0.6 s each to import (``python -X importtime``),
more than the rest of a short simulation. The simulator uses one function of each:

* :func:`pchip` -- the monotone piecewise-cubic Hermite interpolant of Fritsch and Carlson
  (SIAM J. Numer. Anal. 17, 1980; the derivative rule of Fritsch and Butland, SIAM J. Sci. Stat.
  Comput. 5, 1984, as in ``scipy.interpolate.PchipInterpolator``, extrapolating with the end
  pieces);
* :func:`first_order_filter` -- ``y[n] = b0 x[n] + b1 x[n-1] + c y[n-1]``, a first-order IIR
  filter along axis 0 with an initial state, as ``scipy.signal.lfilter([b0, b1], [1, -c], x,
  zi=...)`` computes it (transposed direct form II), in a numba loop over time (a numpy loop when numba
  is switched off).

Both are tested against scipy (tests/test_numerics.py).
"""

from __future__ import annotations

import numpy as np

__all__ = ["pchip", "first_order_filter"]


def _pchip_slopes(h: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Knot derivatives (n, ...) from intervals h (n-1,) and secant slopes m (n-1, ...)."""
    n = m.shape[0] + 1
    hb = h.reshape((-1,) + (1,) * (m.ndim - 1))
    d = np.zeros((n,) + m.shape[1:])
    if n == 2:
        d[0] = d[1] = m[0]
        return d
    w1 = 2.0 * hb[1:] + hb[:-1]
    w2 = hb[1:] + 2.0 * hb[:-1]
    sm = np.sign(m)
    flat = (sm[1:] != sm[:-1]) | (m[1:] == 0.0) | (m[:-1] == 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        whmean = (w1 / m[:-1] + w2 / m[1:]) / (w1 + w2)
        d[1:-1] = np.where(flat, 0.0, 1.0 / whmean)
    d[0] = _edge(h[0], h[1], m[0], m[1])
    d[-1] = _edge(h[-1], h[-2], m[-1], m[-2])
    return d


def _edge(h0: float, h1: float, m0: np.ndarray, m1: np.ndarray) -> np.ndarray:
    """One-sided three-point end derivative, kept shape preserving."""
    d = ((2.0 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
    d = np.where(np.sign(d) != np.sign(m0), 0.0, d)
    return np.where((np.sign(m0) != np.sign(m1)) & (np.abs(d) > np.abs(3.0 * m0)), 3.0 * m0, d)


def pchip(x: np.ndarray, y: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Monotone cubic interpolation of samples ``y`` at knots ``x``, evaluated at ``t``.

    x : (n,) float64, strictly increasing, n >= 2 (any unit);
    y : (n, ...) float64 (any unit), interpolated along axis 0;
    t : (K,) float64, same unit as x (outside [x0, x_{n-1}] the end cubics extrapolate)
    -> (K, ...) float64, same unit as y.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if x.ndim != 1 or x.shape[0] < 2 or y.shape[0] != x.shape[0]:
        raise ValueError(f"pchip needs n >= 2 knots and one sample per knot (x {x.shape}, y {y.shape})")
    h = np.diff(x)
    if np.any(h <= 0):
        raise ValueError("pchip knots must be strictly increasing")
    hb = h.reshape((-1,) + (1,) * (y.ndim - 1))
    m = np.diff(y, axis=0) / hb
    d = _pchip_slopes(h, m)
    tt = (d[:-1] + d[1:] - 2.0 * m) / hb
    c0 = tt / hb
    c1 = (m - d[:-1]) / hb - tt
    i = np.clip(np.searchsorted(x, t, side="right") - 1, 0, len(x) - 2)
    s = (t - x[i]).reshape((-1,) + (1,) * (y.ndim - 1))
    return ((c0[i] * s + c1[i]) * s + d[:-1][i]) * s + y[:-1][i]


def first_order_filter(b0: float, b1: float, c: float, x: np.ndarray,
                       zi: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``y[n] = b0 x[n] + z[n-1]``, ``z[n] = b1 x[n] + c y[n]`` along axis 0 (transposed direct
    form II of ``b = [b0, b1]``, ``a = [1, -c]``; ``z[-1] = zi``, zero when None).

    x : (T, ...) float64 (any unit); zi : (...) or (1, ...) float64, the filter state before x[0]
    -> (y (T, ...) float64, zf (1, ...) float64 the state after the last sample)
    """
    x = np.asarray(x, dtype=np.float64)
    z = np.zeros(x.shape[1:]) if zi is None else np.array(zi, dtype=np.float64).reshape(x.shape[1:])
    from softsense._numba import kernel_module, numba_disabled

    k = None if numba_disabled() else kernel_module("softsense._numerics_kernels")
    if k is not None:
        z2 = np.ascontiguousarray(z.reshape(-1), dtype=np.float64)
        y = k.first_order_filter_2d(float(b0), float(b1), float(c),
                                    np.ascontiguousarray(x.reshape(x.shape[0], -1)), z2)
        return y.reshape(x.shape), z2.reshape((1,) + x.shape[1:])
    y = np.empty_like(x)
    for n in range(x.shape[0]):
        yn = b0 * x[n] + z
        y[n] = yn
        z = b1 * x[n] + c * yn
    return y, z[None, ...]
