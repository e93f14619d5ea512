"""Error metrics of shape predictions, in the paper's terms.

* Rotations: Tait-Bryan angles, intrinsic z-y'-x'' (yaw, pitch, roll), ``R = Rz(yaw) Ry(pitch)
  Rx(roll)``; errors are absolute angle differences wrapped into [0, 180] degrees, plus the
  geodesic angle of ``R_pred^T R_true``.
* Translations: length of the difference vector, mm.
* Surfaces: distance between each captured marker and its (u, v) point on the predicted
  surface, mm.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from softsense.shape.bezier import bezier_evaluate

__all__ = [
    "RotationErrors",
    "ErrorSummary",
    "matrix_to_euler_zyx",
    "euler_zyx_to_matrix",
    "rotation_errors_deg",
    "translation_error_mm",
    "surface_error_mm",
    "project_to_so3",
    "summarize_errors",
]

# Below this cos(pitch) the yaw/roll split is arbitrary (gimbal lock): roll is set to 0.
_GIMBAL = 1e-9


class RotationErrors(NamedTuple):
    """Per-frame rotation errors, degrees, each (T,) float64 in [0, 180]."""

    yaw: np.ndarray
    pitch: np.ndarray
    roll: np.ndarray
    geodesic: np.ndarray


class ErrorSummary(NamedTuple):
    """Statistics of an error sample (units of the sample), NaN ignored.

    ``std`` is the population standard deviation (ddof = 0); ``p95`` the 95th percentile
    (linear interpolation); ``n`` the number of finite values. All NaN when ``n == 0``.
    """

    mean: float
    std: float
    median: float
    p95: float
    max: float
    n: int


def matrix_to_euler_zyx(R: np.ndarray) -> np.ndarray:
    """Intrinsic z-y'-x'' Tait-Bryan angles of rotation matrices.

    Parameters
    ----------
    R : (..., 3, 3) float64 rotation matrices

    Returns
    -------
    (..., 3) float64 radians ``(yaw, pitch, roll)`` with ``R = Rz(yaw) Ry(pitch) Rx(roll)``;
    yaw, roll in (-pi, pi], pitch in [-pi/2, pi/2]. At gimbal lock (pitch = +-pi/2) roll = 0.
    """
    R = np.asarray(R, dtype=np.float64)
    c = np.hypot(R[..., 0, 0], R[..., 1, 0])
    pitch = np.arctan2(-R[..., 2, 0], c)
    lock = c < _GIMBAL
    yaw = np.where(lock, np.arctan2(-R[..., 0, 1], R[..., 1, 1]), np.arctan2(R[..., 1, 0], R[..., 0, 0]))
    roll = np.where(lock, 0.0, np.arctan2(R[..., 2, 1], R[..., 2, 2]))
    return np.stack([yaw, pitch, roll], axis=-1)


def euler_zyx_to_matrix(angles: np.ndarray) -> np.ndarray:
    """Rotation matrices ``Rz(yaw) Ry(pitch) Rx(roll)``.

    Parameters
    ----------
    angles : (..., 3) float64 radians ``(yaw, pitch, roll)``

    Returns
    -------
    (..., 3, 3) float64 rotation matrices
    """
    a = np.asarray(angles, dtype=np.float64)
    cy, sy = np.cos(a[..., 0]), np.sin(a[..., 0])
    cp, sp = np.cos(a[..., 1]), np.sin(a[..., 1])
    cr, sr = np.cos(a[..., 2]), np.sin(a[..., 2])
    R = np.empty(a.shape[:-1] + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def _wrap_abs_deg(d: np.ndarray) -> np.ndarray:
    """|d| wrapped into [0, 180] degrees."""
    return np.abs((d + 180.0) % 360.0 - 180.0)


def rotation_errors_deg(R_pred: np.ndarray, R_true: np.ndarray) -> RotationErrors:
    """Rotation errors per frame, degrees.

    Parameters
    ----------
    R_pred : (T, 3, 3) float64 predicted rotations (robot frame)
    R_true : (T, 3, 3) float64 reference rotations

    Returns
    -------
    RotationErrors(yaw, pitch, roll, geodesic), each (T,) float64 degrees in [0, 180]:
    absolute differences of the z-y'-x'' angles (wrapped), and the angle of ``R_pred^T R_true``.
    """
    R_pred = np.asarray(R_pred, dtype=np.float64)
    R_true = np.asarray(R_true, dtype=np.float64)
    d = np.rad2deg(matrix_to_euler_zyx(R_pred) - matrix_to_euler_zyx(R_true))
    e = _wrap_abs_deg(d)
    M = np.einsum("...ji,...jk->...ik", R_pred, R_true)
    tr = M[..., 0, 0] + M[..., 1, 1] + M[..., 2, 2]
    v = np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], axis=-1)
    geo = np.rad2deg(np.arctan2(0.5 * np.linalg.norm(v, axis=-1), 0.5 * (tr - 1.0)))
    return RotationErrors(e[..., 0], e[..., 1], e[..., 2], geo)


def translation_error_mm(T_pred: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """Length of the translation error.

    T_pred, T_true : (T, 3) float64 metres, robot frame. Returns (T,) float64 millimetres.
    """
    d = np.asarray(T_pred, dtype=np.float64) - np.asarray(T_true, dtype=np.float64)
    return 1e3 * np.linalg.norm(d, axis=-1)


def surface_error_mm(ctrl_pred: np.ndarray, uv: np.ndarray, markers_true: np.ndarray) -> np.ndarray:
    """Distance between each captured marker and its point on the predicted surface.

    Parameters
    ----------
    ctrl_pred : (T, m + 1, n + 1, 3) float64 predicted control points, metres, robot frame
    uv : (M, 2) float64 marker parameters
    markers_true : (T, M, 3) float64 captured markers, metres, robot frame; NaN = missing

    Returns
    -------
    (T, M) float64 millimetres; NaN where the marker is missing
    """
    p = bezier_evaluate(ctrl_pred, uv)
    return 1e3 * np.linalg.norm(p - np.asarray(markers_true, dtype=np.float64), axis=-1)


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius norm) to each matrix, via SVD with det fixed to +1.

    M : (..., 3, 3) float64. Returns (..., 3, 3) float64 proper rotations.
    """
    M = np.asarray(M, dtype=np.float64)
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def summarize_errors(e: np.ndarray) -> ErrorSummary:
    """Mean, std, median, p95, max and count of the finite values of ``e`` (any shape)."""
    x = np.asarray(e, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    if x.size == 0:
        nan = float("nan")
        return ErrorSummary(nan, nan, nan, nan, nan, 0)
    return ErrorSummary(float(x.mean()), float(x.std()), float(np.median(x)),
                        float(np.percentile(x, 95)), float(x.max()), int(x.size))
