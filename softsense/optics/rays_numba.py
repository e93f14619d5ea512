"""A small brute-force ray engine in numba, for small meshes and few rays.

Möller-Trumbore against every triangle, in float64, with an early exit per ray for occlusion
queries. No acceleration structure, so ``build`` costs only copying the triangle edges
(microseconds) where Open3D's Embree scene costs ~1 ms plus a ~0.7 s import: the right engine
for one-bellows scenes with a hundred rays (the joint's exact direct-term fallback in
``softsense.synth_optics``), the wrong one for thousands of rays against 10k+ triangles. It
gives the same answers as :class:`~softsense.optics.rays.NumpyEngine` (same arithmetic; tested).
numba is imported on first use.
"""

from __future__ import annotations

import numpy as np

from softsense.optics.rays import RayHits, _check_mesh

__all__ = ["NumbaEngine"]

_KERNELS: dict = {}


def _kernels():
    if not _KERNELS:
        import numba

        @numba.njit(cache=True, nogil=True, inline="always")
        def _hit_t(ox, oy, oz, dx, dy, dz, tri, f):
            # t of the hit of ray (o, d) with triangle f, inf if missed (t <= 0 excluded);
            # the same operations as NumpyEngine._t_all. tri[f] = v0 (0:3), e1 (3:6), e2 (6:9)
            e1x, e1y, e1z = tri[f, 3], tri[f, 4], tri[f, 5]
            e2x, e2y, e2z = tri[f, 6], tri[f, 7], tri[f, 8]
            px = dy * e2z - dz * e2y
            py = dz * e2x - dx * e2z
            pz = dx * e2y - dy * e2x
            det = e1x * px + e1y * py + e1z * pz
            if not abs(det) > 1e-300:
                return np.inf
            inv = 1.0 / det
            sx = ox - tri[f, 0]
            sy = oy - tri[f, 1]
            sz = oz - tri[f, 2]
            u = (sx * px + sy * py + sz * pz) * inv
            if u < 0.0 or u > 1.0:
                return np.inf
            qx = sy * e1z - sz * e1y
            qy = sz * e1x - sx * e1z
            qz = sx * e1y - sy * e1x
            w = (dx * qx + dy * qy + dz * qz) * inv
            if w < 0.0 or u + w > 1.0:
                return np.inf
            t = (e2x * qx + e2y * qy + e2z * qz) * inv
            return t if t > 0.0 else np.inf

        @numba.njit(cache=True, nogil=True)
        def occluded(o, d, tm, tri, box):
            # box[f] = (min xyz, max xyz) of triangle f: a triangle whose box misses the
            # segment's box cannot block it
            out = np.zeros(len(o), dtype=np.bool_)
            for r in range(len(o)):
                ox, oy, oz = o[r, 0], o[r, 1], o[r, 2]
                dx, dy, dz = d[r, 0], d[r, 1], d[r, 2]
                t1 = tm[r]
                ex, ey, ez = ox + t1 * dx, oy + t1 * dy, oz + t1 * dz
                lx, hx = min(ox, ex), max(ox, ex)
                ly, hy = min(oy, ey), max(oy, ey)
                lz, hz = min(oz, ez), max(oz, ez)
                for f in range(len(tri)):
                    if (box[f, 0] > hx or box[f, 3] < lx or box[f, 1] > hy or box[f, 4] < ly
                            or box[f, 2] > hz or box[f, 5] < lz):
                        continue
                    if _hit_t(ox, oy, oz, dx, dy, dz, tri, f) < t1:
                        out[r] = True
                        break
            return out

        @numba.njit(cache=True, nogil=True)
        def closest(o, d, tri):
            t_out = np.full(len(o), np.inf)
            f_out = np.full(len(o), -1, dtype=np.int64)
            for r in range(len(o)):
                ox, oy, oz = o[r, 0], o[r, 1], o[r, 2]
                dx, dy, dz = d[r, 0], d[r, 1], d[r, 2]
                for f in range(len(tri)):
                    t = _hit_t(ox, oy, oz, dx, dy, dz, tri, f)
                    if t < t_out[r]:
                        t_out[r] = t
                        f_out[r] = f
            return t_out, f_out

        _KERNELS.update(occluded=occluded, closest=closest)
    return _KERNELS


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
