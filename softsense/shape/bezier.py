"""Tensor-product Bézier surface patches: basis, evaluation, least-squares fitting.

A patch of degree (m, n) has control points ``c[i, j]`` (i = 0..m, j = 0..n) and maps
``(u, v)`` in [0, 1]^2 to ``p(u, v) = sum_ij B_{i,m}(u) B_{j,n}(v) c[i, j]`` with the Bernstein
polynomials ``B_{i,m}(u) = C(m, i) u^i (1 - u)^(m - i)``. The ``shape`` argument everywhere is
the control grid's shape ``(m + 1, n + 1)``; flattened control points are row-major
(index ``i * (n + 1) + j``). ``u`` goes with the first control index ``i``, ``v`` with ``j``;
for the membrane, ``u`` is the normalised robot-frame x and ``v`` the normalised y
(:func:`uv_from_planar`).

Fitting (the paper's energy ``E = sum_k |p_k - p(u_k, v_k)|^2``) is linear least squares in
the control points; each coordinate is fitted independently with the same basis.
"""

from __future__ import annotations

from math import comb
from typing import NamedTuple

import numpy as np

from softsense.errors import FitError

__all__ = [
    "BezierFit",
    "BezierFitBatch",
    "bernstein",
    "bezier_basis",
    "bezier_evaluate",
    "grid_basis",
    "bezier_grid",
    "fit_bezier",
    "fit_bezier_batch",
    "uv_from_planar",
]


class BezierFit(NamedTuple):
    """Result of :func:`fit_bezier`.

    Attributes
    ----------
    ctrl : (m + 1, n + 1, 3) float64 control points, units/frame of the input points
    rms : float, RMS distance between used points and their surface points
    max_error : float, largest such distance
    n_used : number of points used (rows without NaN)
    """

    ctrl: np.ndarray
    rms: float
    max_error: float
    n_used: int


class BezierFitBatch(NamedTuple):
    """Result of :func:`fit_bezier_batch` (T frames).

    Attributes
    ----------
    ctrl : (T, m + 1, n + 1, 3) float64 control points; NaN where ``ok`` is False
    rms : (T,) float64 RMS point-to-surface-point distance; NaN where not ok
    max_error : (T,) float64 largest distance; NaN where not ok
    ok : (T,) bool, False where too few markers or a rank-deficient basis
    n_used : (T,) int64 markers used per frame
    """

    ctrl: np.ndarray
    rms: np.ndarray
    max_error: np.ndarray
    ok: np.ndarray
    n_used: np.ndarray


def _check_shape(shape) -> tuple[int, int]:
    try:
        a, b = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape must be two ints (m + 1, n + 1), got {shape!r}") from None
    if a < 1 or b < 1:
        raise ValueError(f"control grid shape must be at least (1, 1), got {shape!r}")
    return a, b


def bernstein(degree: int, t: np.ndarray) -> np.ndarray:
    """Bernstein basis polynomials of one degree.

    Parameters
    ----------
    degree : polynomial degree d >= 0
    t : (N,) float64 parameters (normally in [0, 1]; values outside extrapolate)

    Returns
    -------
    (N, d + 1) float64, column i = ``C(d, i) t^i (1 - t)^(d - i)``
    """
    if degree < 0:
        raise ValueError("degree must be >= 0")
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    i = np.arange(degree + 1)
    c = np.array([comb(degree, k) for k in i], dtype=np.float64)
    return c * t[:, None] ** i * (1.0 - t[:, None]) ** (degree - i)


def bezier_basis(uv: np.ndarray, shape=(5, 5)) -> np.ndarray:
    """Tensor-product basis matrix.

    Parameters
    ----------
    uv : (N, 2) float64 parameters (u, v)
    shape : control grid shape (m + 1, n + 1)

    Returns
    -------
    (N, (m + 1)(n + 1)) float64, column ``i * (n + 1) + j`` = ``B_{i,m}(u) B_{j,n}(v)``
    """
    a, b = _check_shape(shape)
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must be (N, 2), got {uv.shape}")
    Bu = bernstein(a - 1, uv[:, 0])
    Bv = bernstein(b - 1, uv[:, 1])
    return (Bu[:, :, None] * Bv[:, None, :]).reshape(uv.shape[0], a * b)


def bezier_evaluate(ctrl: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Surface points at parameters ``uv``.

    Parameters
    ----------
    ctrl : (m + 1, n + 1, 3) or (T, m + 1, n + 1, 3) float64 control points (metres, any frame)
    uv : (N, 2) float64 parameters

    Returns
    -------
    (N, 3) or (T, N, 3) float64 surface points, units/frame of ``ctrl``
    """
    ctrl = np.asarray(ctrl, dtype=np.float64)
    if ctrl.ndim not in (3, 4) or ctrl.shape[-1] != 3:
        raise ValueError(f"ctrl must be (m+1, n+1, 3) or (T, m+1, n+1, 3), got {ctrl.shape}")
    shape = ctrl.shape[-3:-1]
    B = bezier_basis(uv, shape)
    flat = ctrl.reshape(ctrl.shape[:-3] + (shape[0] * shape[1], 3))
    return np.matmul(B, flat)


def grid_basis(shape=(5, 5), resolution=(30, 30)) -> np.ndarray:
    """Precomputed basis for a regular (u, v) grid, to evaluate many surfaces fast.

    Parameters
    ----------
    shape : control grid shape (m + 1, n + 1)
    resolution : (Ru, Rv) samples along u and v (u = linspace(0, 1, Ru), v likewise)

    Returns
    -------
    (Ru * Rv, (m + 1)(n + 1)) float64, row ``a * Rv + b`` is the basis at ``(u_a, v_b)``
    """
    ru, rv = _check_shape(resolution)
    u = np.linspace(0.0, 1.0, ru)
    v = np.linspace(0.0, 1.0, rv)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    return bezier_basis(np.stack([uu.ravel(), vv.ravel()], axis=1), shape)


def bezier_grid(ctrl: np.ndarray, resolution=(30, 30), basis: np.ndarray | None = None) -> np.ndarray:
    """The surface sampled on a regular (u, v) grid.

    Parameters
    ----------
    ctrl : (m + 1, n + 1, 3) or (T, m + 1, n + 1, 3) float64 control points
    resolution : (Ru, Rv) grid size
    basis : optional precomputed ``grid_basis(ctrl shape, resolution)``; one matmul then

    Returns
    -------
    (Ru, Rv, 3) or (T, Ru, Rv, 3) float64 points, ``out[a, b] = p(u_a, v_b)``
    """
    ctrl = np.asarray(ctrl, dtype=np.float64)
    shape = ctrl.shape[-3:-1]
    ru, rv = _check_shape(resolution)
    if basis is None:
        basis = grid_basis(shape, (ru, rv))
    if basis.shape != (ru * rv, shape[0] * shape[1]):
        raise ValueError(f"basis {basis.shape} does not match ctrl {ctrl.shape} and resolution {(ru, rv)}")
    flat = ctrl.reshape(ctrl.shape[:-3] + (shape[0] * shape[1], 3))
    return np.matmul(basis, flat).reshape(ctrl.shape[:-3] + (ru, rv, 3))


def uv_from_planar(xy: np.ndarray, extent) -> np.ndarray:
    """Normalised patch parameters from planar positions.

    Parameters
    ----------
    xy : (N, 2) float64, metres, planar (flat reference) positions in the robot frame
    extent : (x0, x1, y0, y1) metres, the patch domain

    Returns
    -------
    (N, 2) float64 ``(u, v) = ((x - x0) / (x1 - x0), (y - y0) / (y1 - y0))``
    """
    x0, x1, y0, y1 = (float(e) for e in extent)
    if x1 == x0 or y1 == y0:
        raise ValueError(f"surface extent {extent!r} is empty")
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([(xy[..., 0] - x0) / (x1 - x0), (xy[..., 1] - y0) / (y1 - y0)], axis=-1)


def _solve(B: np.ndarray, pts: np.ndarray):
    """Least squares for several frames sharing one basis subset.

    B (K, P) basis rows of the used markers; pts (F, K, 3). Returns ctrl (F, P, 3), rms (F,),
    max (F,), or None when B is rank deficient.
    """
    K, P = B.shape
    if K < P:
        return None
    s = np.linalg.svd(B, compute_uv=False)
    if s[-1] <= max(K, P) * np.finfo(float).eps * s[0]:
        return None
    pinv = np.linalg.pinv(B)
    ctrl = np.matmul(pinv, pts)
    res = np.matmul(B, ctrl) - pts
    d = np.sqrt((res * res).sum(axis=2))
    return ctrl, np.sqrt((d * d).mean(axis=1)), d.max(axis=1)


def fit_bezier(points: np.ndarray, uv: np.ndarray, shape=(5, 5)) -> BezierFit:
    """Least-squares Bézier patch through markers with known parameters.

    Parameters
    ----------
    points : (N, 3) float64 marker positions, metres, robot frame; NaN rows = missing markers
    uv : (N, 2) float64 marker parameters (flat-reference positions, :func:`uv_from_planar`)
    shape : control grid shape (m + 1, n + 1); the paper uses (5, 5)

    Returns
    -------
    BezierFit(ctrl (m + 1, n + 1, 3), rms, max_error, n_used)

    Raises
    ------
    FitError
        fewer usable markers than control points, or a rank-deficient basis (e.g. all
        usable markers on a few lines of the parameter domain).
    """
    a, b = _check_shape(shape)
    pts = np.asarray(points, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or uv.shape != (pts.shape[0], 2):
        raise ValueError(f"points must be (N, 3) and uv (N, 2); got {pts.shape}, {uv.shape}")
    good = np.isfinite(pts).all(axis=1) & np.isfinite(uv).all(axis=1)
    n = int(good.sum())
    if n < a * b:
        raise FitError(f"Bezier fit with {a}x{b} control points needs at least {a * b} markers; "
                       f"got {n} usable of {pts.shape[0]}")
    out = _solve(bezier_basis(uv[good], (a, b)), pts[good][None])
    if out is None:
        raise FitError(f"Bezier fit with {a}x{b} control points: the markers' (u, v) do not "
                       f"determine the control points (rank-deficient basis)")
    ctrl, rms, mx = out
    return BezierFit(ctrl[0].reshape(a, b, 3), float(rms[0]), float(mx[0]), n)


def fit_bezier_batch(points: np.ndarray, uv: np.ndarray, shape=(5, 5)) -> BezierFitBatch:
    """:func:`fit_bezier` for T frames: one pseudo-inverse per pattern of missing markers.

    Parameters
    ----------
    points : (T, N, 3) float64 marker positions, metres, robot frame; NaN = missing
    uv : (N, 2) float64 marker parameters, shared by all frames
    shape : control grid shape (m + 1, n + 1)

    Returns
    -------
    BezierFitBatch(ctrl (T, m + 1, n + 1, 3), rms (T,), max_error (T,), ok (T,), n_used (T,));
    frames that cannot be fitted get ok = False and NaN (no exception).
    """
    a, b = _check_shape(shape)
    pts = np.asarray(points, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    if pts.ndim != 3 or pts.shape[2] != 3 or uv.shape != (pts.shape[1], 2):
        raise ValueError(f"points must be (T, N, 3) and uv (N, 2); got {pts.shape}, {uv.shape}")
    T, N, _ = pts.shape
    P = a * b
    ctrl = np.full((T, P, 3), np.nan)
    rms = np.full(T, np.nan)
    mx = np.full(T, np.nan)
    ok = np.zeros(T, dtype=bool)
    good = np.isfinite(pts).all(axis=2) & np.isfinite(uv).all(axis=1)[None, :]
    n_used = good.sum(axis=1).astype(np.int64)
    if T == 0:
        return BezierFitBatch(ctrl.reshape(0, a, b, 3), rms, mx, ok, n_used)
    B_all = bezier_basis(np.where(np.isfinite(uv), uv, 0.0), (a, b))
    patterns, inverse = np.unique(good, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    for k, pat in enumerate(patterns):
        frames = np.flatnonzero(inverse == k)
        if pat.sum() < P:
            continue
        out = _solve(B_all[pat], pts[frames][:, pat, :])
        if out is None:
            continue
        ctrl[frames], rms[frames], mx[frames] = out
        ok[frames] = True
    return BezierFitBatch(ctrl.reshape(T, a, b, 3), rms, mx, ok, n_used)
