"""numba kernels of :class:`softsense.optics.rays_numba.NumbaEngine` (imported lazily: importing
this module imports numba). Module-level functions so that ``cache=True`` finds them again in
a new process. Brute-force Möller-Trumbore in float64 with the arithmetic of
:class:`~softsense.optics.rays.NumpyEngine`; ``tri[f]`` = (v0, e1, e2) of triangle f (9 floats),
``box[f]`` = (min xyz, max xyz); rays ``o`` (N, 3) m, ``d`` (N, 3) unit, ``tm`` (N,) m.
"""

import numba
import numpy as np

__all__ = ["occluded", "closest"]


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
