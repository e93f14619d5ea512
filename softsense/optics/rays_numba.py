"""A small brute-force ray engine in numba, for small meshes and few rays.

Möller-Trumbore against every triangle, in float64, with an early exit per ray for occlusion
queries. No acceleration structure, so ``build`` costs only copying the triangle edges
(microseconds) where Open3D's Embree scene costs ~1 ms plus a ~0.7 s import: the right engine
for one-bellows scenes with a hundred rays (the joint's exact direct-term fallback in
``softsense.synth.tables``), the wrong one for thousands of rays against 10k+ triangles. It
gives the same answers as :class:`~softsense.optics.rays.NumpyEngine` (same arithmetic; tested).
numba is imported on first use.
"""

from __future__ import annotations

import numpy as np

from typing import NamedTuple

from softsense.errors import ConfigError
from softsense.optics.raytypes import RayHits, _check_mesh

__all__ = ["NumbaEngine", "BVHTopology", "bvh_topology"]


def _kernels():
    from softsense._numba import kernel_module

    mod = kernel_module("softsense.optics._ray_kernels")
    if mod is None:
        raise ConfigError("ray engine 'numba' needs numba installed")
    return {"occluded": mod.occluded, "closest": mod.closest}


class NumbaEngine:
    """Brute-force Möller-Trumbore in float64, compiled with numba (see the module docstring)."""

    def __init__(self) -> None:
        self._tri = np.zeros((0, 9))
        self._box = np.zeros((0, 6))

    def build(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        """vertices (V, 3) float64 m; faces (F, 3) int vertex indices."""
        v, f = _check_mesh(vertices, faces)
        p = v[f]  # (F, 3, 3)
        self._tri = np.ascontiguousarray(np.concatenate([p[:, 0], p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]], axis=1))
        self._box = np.ascontiguousarray(np.concatenate([p.min(axis=1), p.max(axis=1)], axis=1))

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, tmax: np.ndarray) -> np.ndarray:
        """(N,) bool: a triangle on the segment origin + t dir, 0 < t < tmax; origins (N, 3) m,
        dirs (N, 3) unit, tmax (N,) m."""
        o = np.ascontiguousarray(np.asarray(origins, dtype=np.float64).reshape(-1, 3))
        d = np.ascontiguousarray(np.asarray(dirs, dtype=np.float64).reshape(-1, 3))
        tm = np.ascontiguousarray(np.broadcast_to(np.asarray(tmax, dtype=np.float64), (len(o),)))
        if len(self._tri) == 0 or len(o) == 0:
            return np.zeros(len(o), dtype=bool)
        return _kernels()["occluded"](o, d, tm, self._tri, self._box)

    def closest_hit(self, origins: np.ndarray, dirs: np.ndarray) -> RayHits:
        """Closest triangle along each ray (t > 0); origins (N, 3) m, dirs (N, 3) unit."""
        o = np.ascontiguousarray(np.asarray(origins, dtype=np.float64).reshape(-1, 3))
        d = np.ascontiguousarray(np.asarray(dirs, dtype=np.float64).reshape(-1, 3))
        if len(self._tri) == 0 or len(o) == 0:
            return RayHits(np.full(len(o), np.inf), np.full(len(o), -1, dtype=np.int64))
        t, f = _kernels()["closest"](o, d, self._tri)
        return RayHits(t, f)


class BVHTopology(NamedTuple):
    """A bounding-volume hierarchy over a mesh's faces whose grouping is fixed (its boxes are
    refit per frame from the deformed vertices: ``_ray_kernels.refit``).

    perm : (F,) int64 face order; left : (N,) int64 first child of an inner node, -1 for a
    leaf; start : (N,) int64 second child of an inner node, a leaf's first index into perm;
    count : (N,) int64 faces of a leaf (0 for inner nodes). Node 0 is the root; children come
    after their parent.
    """

    perm: np.ndarray
    left: np.ndarray
    start: np.ndarray
    count: np.ndarray


def bvh_topology(vertices: np.ndarray, faces: np.ndarray, leaf_size: int = 6) -> BVHTopology:
    """Median split of the face centroids along the widest axis until leaves of <= leaf_size
    faces. vertices (V, 3) float64 m, faces (F, 3) int (the grouping only sets the speed of the
    queries, never their answers: any frame of the mesh will do)."""
    v, f = _check_mesh(vertices, faces)
    cen = v[f].mean(axis=1)
    perm = np.arange(len(f), dtype=np.int64)
    left, start, count = [], [], []

    def node(a: int, b: int) -> int:
        i = len(left)
        left.append(-1)
        start.append(a)
        count.append(b - a)
        if b - a > leaf_size:
            c = cen[perm[a:b]]
            ax = int(np.argmax(c.max(axis=0) - c.min(axis=0)))
            perm[a:b] = perm[a:b][np.argsort(c[:, ax], kind="stable")]
            mid = (a + b) // 2
            l_ = node(a, mid)
            r_ = node(mid, b)
            left[i], start[i], count[i] = l_, r_, 0
        return i

    if len(f):
        node(0, len(f))
    return BVHTopology(perm, np.asarray(left, np.int64), np.asarray(start, np.int64), np.asarray(count, np.int64))
