"""Closed-form rigid registration: Horn's unit-quaternion absolute orientation.

Given corresponding points ``src_i`` and ``dst_i``, find the rotation ``R`` and translation
``t`` minimising ``sum_i w_i |dst_i - (R src_i + t)|^2`` (Horn 1987, J. Opt. Soc. Am. A 4(4);
the method the paper cites through Eggert et al. 1997). The optimal translation maps the
weighted centroids onto each other; the optimal rotation is the unit quaternion
``q = (w, x, y, z)`` that is the top eigenvector of a symmetric 4 x 4 matrix built from the
cross-covariance ``S = sum_i w_i (src_i - c_src)(dst_i - c_dst)^T``. A unit quaternion always
gives a proper rotation (det +1), so mirror-image data give the best rotation, never a
reflection.

The fit is unique when the top eigenvalue of that matrix is simple; it is not when the points
are collinear or coincident (the rotation about their line is free) or, more rarely, for
symmetric reflective configurations. Such fits raise :class:`softsense.errors.FitError` in
:func:`fit_rigid` and give ``ok = False`` in :func:`fit_rigid_batch`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from softsense.errors import FitError

__all__ = [
    "RigidFit",
    "RigidFitBatch",
    "fit_rigid",
    "fit_rigid_batch",
    "apply_rigid",
    "quat_wxyz_to_matrix",
]

# Relative eigen-gap below which the rotation is considered not unique.
_GAP_TOL = 1e-9


class RigidFit(NamedTuple):
    """Result of :func:`fit_rigid`.

    Attributes
    ----------
    R : (3, 3) float64, proper rotation (det +1), ``dst ~ R src + t``
    t : (3,) float64, translation, units of the input points (metres in softsense)
    rms : float, weighted RMS residual distance ``sqrt(sum w |r|^2 / sum w)``, input units
    n_used : number of point pairs used (no NaN, weight > 0)
    """

    R: np.ndarray
    t: np.ndarray
    rms: float
    n_used: int


class RigidFitBatch(NamedTuple):
    """Result of :func:`fit_rigid_batch` (T frames).

    Attributes
    ----------
    R : (T, 3, 3) float64, proper rotations; NaN where ``ok`` is False
    t : (T, 3) float64, translations, input units; NaN where ``ok`` is False
    rms : (T,) float64, weighted RMS residual distance, input units; NaN where not ok
    ok : (T,) bool, True where the frame had >= 3 usable, non-degenerate point pairs
    n_used : (T,) int64, usable point pairs per frame
    """

    R: np.ndarray
    t: np.ndarray
    rms: np.ndarray
    ok: np.ndarray
    n_used: np.ndarray


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of unit quaternions.

    Parameters
    ----------
    q : (..., 4) float64, quaternion ``(w, x, y, z)`` (scalar first); normalised here

    Returns
    -------
    (..., 3, 3) float64 rotation matrices (active rotation, ``v' = R v``)
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def _horn_matrix(S: np.ndarray) -> np.ndarray:
    """(T, 4, 4) Horn matrix from (T, 3, 3) cross-covariances ``S[a, b] = sum w src_a dst_b``."""
    Sxx, Sxy, Sxz = S[:, 0, 0], S[:, 0, 1], S[:, 0, 2]
    Syx, Syy, Syz = S[:, 1, 0], S[:, 1, 1], S[:, 1, 2]
    Szx, Szy, Szz = S[:, 2, 0], S[:, 2, 1], S[:, 2, 2]
    N = np.empty((S.shape[0], 4, 4))
    N[:, 0, 0] = Sxx + Syy + Szz
    N[:, 0, 1] = N[:, 1, 0] = Syz - Szy
    N[:, 0, 2] = N[:, 2, 0] = Szx - Sxz
    N[:, 0, 3] = N[:, 3, 0] = Sxy - Syx
    N[:, 1, 1] = Sxx - Syy - Szz
    N[:, 1, 2] = N[:, 2, 1] = Sxy + Syx
    N[:, 1, 3] = N[:, 3, 1] = Szx + Sxz
    N[:, 2, 2] = -Sxx + Syy - Szz
    N[:, 2, 3] = N[:, 3, 2] = Syz + Szy
    N[:, 3, 3] = -Sxx - Syy + Szz
    return N


def _horn_core(src: np.ndarray, dst: np.ndarray, w: np.ndarray):
    """Fit a stack. src, dst (T, N, 3) finite where w > 0 (zeros elsewhere); w (T, N) >= 0.

    Returns R (T,3,3), t (T,3), rms (T,), ok (T,), n_used (T,), reason (T,) int
    (0 ok, 1 too few points, 2 degenerate).
    """
    n_used = (w > 0).sum(axis=1)
    wsum = w.sum(axis=1)
    safe = np.where(wsum > 0, wsum, 1.0)
    c_src = np.einsum("tn,tni->ti", w, src) / safe[:, None]
    c_dst = np.einsum("tn,tni->ti", w, dst) / safe[:, None]
    a = src - c_src[:, None, :]
    b = dst - c_dst[:, None, :]
    S = np.einsum("tn,tni,tnj->tij", w, a, b)
    N = _horn_matrix(S)
    lam, vec = np.linalg.eigh(N)
    q = vec[:, :, 3]
    scale = np.abs(lam).max(axis=1)
    gap = lam[:, 3] - lam[:, 2]
    enough = n_used >= 3
    unique = (scale > 0) & (gap > _GAP_TOL * scale)
    ok = enough & unique
    R = quat_wxyz_to_matrix(q)
    t = c_dst - np.einsum("tij,tj->ti", R, c_src)
    r = dst - (np.einsum("tij,tnj->tni", R, src) + t[:, None, :])
    rms = np.sqrt(np.einsum("tn,tn->t", w, (r * r).sum(axis=2)) / safe)
    R[~ok] = np.nan
    t[~ok] = np.nan
    rms = np.where(ok, rms, np.nan)
    reason = np.where(ok, 0, np.where(enough, 2, 1))
    return R, t, rms, ok, n_used.astype(np.int64), reason, (a, b, w)


def _prepare(src, dst, weights, batch: bool):
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    want = 3 if batch else 2
    if dst.ndim != want or dst.shape[-1] != 3:
        raise ValueError(f"dst must be {'(T, N, 3)' if batch else '(N, 3)'}, got {dst.shape}")
    if batch and src.ndim == 2:
        src = np.broadcast_to(src, dst.shape)
    if src.shape != dst.shape:
        raise ValueError(f"src {src.shape} and dst {dst.shape} differ in shape")
    if weights is None:
        w = np.ones(dst.shape[:-1])
    else:
        w = np.broadcast_to(np.asarray(weights, dtype=np.float64), dst.shape[:-1]).copy()
        if np.any(w < 0):
            raise FitError("rigid fit weights must be non-negative")
    good = np.isfinite(src).all(axis=-1) & np.isfinite(dst).all(axis=-1) & np.isfinite(w) & (w > 0)
    w = np.where(good, w, 0.0)
    src = np.where(good[..., None], src, 0.0)
    dst = np.where(good[..., None], dst, 0.0)
    if not batch:
        src, dst, w = src[None], dst[None], w[None]
    return src, dst, w


def _rank2(x: np.ndarray, w: np.ndarray) -> bool:
    """True if the weighted, centred points ``x`` (N, 3) span at least a plane."""
    sw = np.sqrt(w)[:, None]
    s = np.linalg.svd(x * sw, compute_uv=False)
    return bool(s[0] > 0 and s[1] > _GAP_TOL * s[0])


def fit_rigid(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> RigidFit:
    """Weighted least-squares rigid transform ``dst_i ~ R src_i + t`` (Horn's quaternion method).

    Parameters
    ----------
    src : (N, 3) float64, source points (e.g. bottom-triangle markers), metres, any frame
    dst : (N, 3) float64, corresponding destination points, same units and frame
    weights : (N,) float64 >= 0, or None for equal weights

    Rows with NaN in ``src``, ``dst`` or ``weights`` (and rows of weight 0) are ignored.

    Returns
    -------
    RigidFit(R (3, 3) proper rotation, t (3,), rms float, n_used int)

    Raises
    ------
    FitError
        fewer than 3 usable point pairs, collinear/coincident points, or a non-unique rotation.
    """
    s, d, w = _prepare(src, dst, weights, batch=False)
    R, t, rms, ok, n_used, reason, (a, b, wc) = _horn_core(s, d, w)
    if not ok[0]:
        n_rows = s.shape[1]
        if reason[0] == 1:
            raise FitError(f"rigid fit needs at least 3 point pairs without NaN; got {int(n_used[0])} "
                           f"usable of {n_rows}")
        for label, pts in (("source", a[0]), ("destination", b[0])):
            if not _rank2(pts, wc[0]):
                raise FitError(f"rigid fit: the {label} points are collinear or coincident; "
                               f"the rotation about their line is undetermined")
        raise FitError("rigid fit: the rotation is not unique for these point sets (degenerate "
                       "cross-covariance)")
    return RigidFit(R[0], t[0], float(rms[0]), int(n_used[0]))


def fit_rigid_batch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> RigidFitBatch:
    """:func:`fit_rigid` for T frames at once, vectorised (one ``eigh`` on a (T, 4, 4) stack).

    Parameters
    ----------
    src : (T, N, 3) float64 (or (N, 3), shared by all frames), source points, metres
    dst : (T, N, 3) float64, destination points, same units and frame
    weights : (N,) or (T, N) float64 >= 0, or None for equal weights

    NaN rows are ignored per frame. Frames that cannot be fitted (fewer than 3 usable pairs,
    degenerate geometry) get ``ok = False`` and NaN; no exception is raised for them.

    Returns
    -------
    RigidFitBatch(R (T, 3, 3), t (T, 3), rms (T,), ok (T,) bool, n_used (T,) int64)
    """
    s, d, w = _prepare(src, dst, weights, batch=True)
    if s.shape[0] == 0:
        return RigidFitBatch(np.empty((0, 3, 3)), np.empty((0, 3)), np.empty(0), np.zeros(0, bool),
                             np.zeros(0, np.int64))
    R, t, rms, ok, n_used, _, _ = _horn_core(s, d, w)
    return RigidFitBatch(R, t, rms, ok, n_used)


def apply_rigid(R: np.ndarray, t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``R p + t`` for points ``(..., N, 3)`` with ``R (..., 3, 3)`` and ``t (..., 3)`` (same units)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    return np.einsum("...ij,...nj->...ni", R, points) + t[..., None, :]
