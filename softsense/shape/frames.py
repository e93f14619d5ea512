"""Robot frames from markers, and changing points into them.

A :class:`Frame` is an origin and three unit axes, both in lab (capture) coordinates. The
coordinates of a lab point ``p`` in the frame are ``axes @ (p - origin)`` (rows of ``axes``
are the frame's x, y, z axes). All frames built here are right-handed (``x cross y = z``).

The constructors take any leading batch shape. A single frame (no batch axis) with missing
or degenerate markers raises :class:`softsense.errors.FitError`; batched inputs give NaN
frames for such rows instead (NaN in -> NaN out).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from softsense.errors import FitError

__all__ = [
    "Frame",
    "to_frame",
    "from_frame",
    "to_frame_batch",
    "from_frame_batch",
    "joint_frame",
    "membrane_frame",
]

_EPS = 1e-12


class Frame(NamedTuple):
    """A rigid frame given in lab coordinates.

    Attributes
    ----------
    origin : (..., 3) float64, metres, lab frame
    axes : (..., 3, 3) float64, rows are the unit x, y, z axes in lab coordinates
        (a rotation matrix: lab -> frame coordinates is ``axes @ (p - origin)``)
    """

    origin: np.ndarray
    axes: np.ndarray


def to_frame(points: np.ndarray, frame: Frame) -> np.ndarray:
    """Coordinates of lab points in one frame.

    Parameters
    ----------
    points : (..., 3) float64, metres, lab frame
    frame : a single Frame (origin (3,), axes (3, 3))

    Returns
    -------
    (..., 3) float64, metres, in ``frame``
    """
    p = np.asarray(points, dtype=np.float64)
    return (p - np.asarray(frame.origin)) @ np.asarray(frame.axes).T


def from_frame(points: np.ndarray, frame: Frame) -> np.ndarray:
    """Lab coordinates of points given in one frame (inverse of :func:`to_frame`).

    points : (..., 3) float64, metres, in ``frame``; returns (..., 3) metres, lab frame.
    """
    p = np.asarray(points, dtype=np.float64)
    return p @ np.asarray(frame.axes) + np.asarray(frame.origin)


def to_frame_batch(points: np.ndarray, frame: Frame) -> np.ndarray:
    """Per-frame change of coordinates: frame ``k`` applies to ``points[k]``.

    Parameters
    ----------
    points : (T, ..., 3) float64, metres, lab frame
    frame : Frame with origin (T, 3) and axes (T, 3, 3)

    Returns
    -------
    (T, ..., 3) float64, metres, each row in its own frame (NaN where the frame is NaN)
    """
    p = np.asarray(points, dtype=np.float64)
    o = np.asarray(frame.origin, dtype=np.float64)
    A = np.asarray(frame.axes, dtype=np.float64)
    T = p.shape[0]
    if o.shape != (T, 3) or A.shape != (T, 3, 3):
        raise ValueError(f"batch frame must have origin (T, 3), axes (T, 3, 3) with T={T}; got "
                         f"{o.shape}, {A.shape}")
    flat = p.reshape(T, -1, 3) - o[:, None, :]
    return np.einsum("tij,tnj->tni", A, flat).reshape(p.shape)


def from_frame_batch(points: np.ndarray, frame: Frame) -> np.ndarray:
    """Inverse of :func:`to_frame_batch`: (T, ..., 3) in-frame points -> (T, ..., 3) lab, metres."""
    p = np.asarray(points, dtype=np.float64)
    o = np.asarray(frame.origin, dtype=np.float64)
    A = np.asarray(frame.axes, dtype=np.float64)
    T = p.shape[0]
    flat = p.reshape(T, -1, 3)
    return (np.einsum("tji,tnj->tni", A, flat) + o[:, None, :]).reshape(p.shape)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > _EPS, v / np.where(n > 0, n, 1.0), np.nan)


def _finish(origin: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray, single: bool,
            what: str) -> Frame:
    axes = np.stack([x, y, z], axis=-2)
    bad = ~(np.isfinite(axes).all(axis=(-2, -1)) & np.isfinite(origin).all(axis=-1))
    axes = np.where(bad[..., None, None], np.nan, axes)
    origin = np.where(bad[..., None], np.nan, origin)
    if single and bool(bad):
        raise FitError(f"{what}: markers missing (NaN) or degenerate (coincident/collinear)")
    return Frame(origin, axes)


def joint_frame(bottom: np.ndarray, y_index: int = 0, up_hint: np.ndarray | None = None) -> Frame:
    """The continuum joint's robot frame from its bottom-triangle markers.

    Origin at the triangle's centroid; z along the triangle's normal; y from the origin towards
    marker ``y_index``, projected into the triangle plane; x = y cross z.

    Parameters
    ----------
    bottom : (..., 3, 3) float64, metres, lab frame: the three bottom markers (B1, B2, B3)
    y_index : which of the three markers the y axis points to
    up_hint : (..., 3) float64, metres, lab frame, a point on the "up" side (e.g. the top
        triangle's centroid): z is chosen to point towards it. Without it (or where it is
        NaN), z follows the marker order: ``(b1 - b0) x (b2 - b0)`` (counter-clockwise
        markers seen from above give z up).

    Returns
    -------
    Frame(origin (..., 3), axes (..., 3, 3)); NaN rows for missing/collinear markers in a
    batch; a single frame raises FitError instead.
    """
    b = np.asarray(bottom, dtype=np.float64)
    if b.shape[-2:] != (3, 3):
        raise ValueError(f"bottom must be (..., 3, 3), got {b.shape}")
    if not 0 <= y_index < 3:
        raise ValueError("y_index must be 0, 1 or 2")
    single = b.ndim == 2
    origin = b.mean(axis=-2)
    z = _unit(np.cross(b[..., 1, :] - b[..., 0, :], b[..., 2, :] - b[..., 0, :]))
    if up_hint is not None:
        h = np.asarray(up_hint, dtype=np.float64)
        s = np.einsum("...i,...i->...", z, h - origin)
        flip = np.isfinite(s) & (s < 0)
        z = np.where(flip[..., None], -z, z)
    d = b[..., y_index, :] - origin
    y = _unit(d - np.einsum("...i,...i->...", d, z)[..., None] * z)
    x = np.cross(y, z)
    return _finish(origin, x, y, z, single, "joint frame")


def membrane_frame(frame_markers: np.ndarray) -> Frame:
    """The membrane's robot frame from the markers on its rigid frame.

    Origin at the centroid of all K markers; x along marker0 -> marker1; y along marker0 ->
    marker3, orthogonalised against x (Gram-Schmidt); z = x cross y (up for the
    counter-clockwise corner order F1..F4 of the layout).

    Parameters
    ----------
    frame_markers : (..., K, 3) float64, metres, lab frame, K >= 4 (F1, F2, F3, F4, ...)

    Returns
    -------
    Frame(origin (..., 3), axes (..., 3, 3)); NaN rows for missing/degenerate markers in a
    batch; a single frame raises FitError instead.
    """
    f = np.asarray(frame_markers, dtype=np.float64)
    if f.ndim < 2 or f.shape[-1] != 3 or f.shape[-2] < 4:
        raise ValueError(f"frame_markers must be (..., K>=4, 3), got {f.shape}")
    single = f.ndim == 2
    origin = f.mean(axis=-2)
    x = _unit(f[..., 1, :] - f[..., 0, :])
    d = f[..., 3, :] - f[..., 0, :]
    y = _unit(d - np.einsum("...i,...i->...", d, x)[..., None] * x)
    z = np.cross(x, y)
    return _finish(origin, x, y, z, single, "membrane frame")
