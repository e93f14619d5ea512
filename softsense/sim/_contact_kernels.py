"""Numba kernels for the two-body surface contact of :mod:`softsense.sim.shell` (the fast backend).

Imported lazily by ``softsense.sim.shell._contact_module`` (importing softsense does not import
numba). The numpy reference is ``shell._candidate_coords`` / ``surface_selection`` /
``surface_inside`` / ``surface_contact_terms``; these kernels evaluate the same formulas node
by node (``tests/sim/test_shell_contact.py`` checks the parity):

* :func:`select_kernel` : the candidate triangle under each contact node (the one whose (x, y)
  projection contains the node's (x, y), else the one it is closest to in barycentric terms,
  the first on ties, as ``np.argmax``), optionally keeping the previous one while the node is
  still inside it up to ``keep_tol``; also the best score per node (``surface_inside``).
* :func:`contact_kernel` : the penalty energy of the selected triangles, its exact gradient
  added into the flat gradient ``g (3N,)`` and the Gauss-Newton Hessian ``ka act u u^T`` added
  entry by entry into the CSR data through precomputed slots (one (144,) row of CSR slots per
  contact node and candidate, ``nnz`` = the dump slot for fixed DOFs, never written).

Compiled on first use with ``cache=True``. Callers pass C-contiguous float64 / int64 arrays,
Python ints, floats and bools only (one specialisation per kernel).

Units: SI (m, N, J), as in :mod:`softsense.sim.shell`.
"""

from __future__ import annotations

import numba
import numpy as np

_jit = numba.njit(cache=True, error_model="numpy", nogil=True)


@_jit
def _coords(x, c, t0, t1, t2):
    """Barycentric (l1, l2) of node c's (x, y) in triangle (t0, t1, t2)'s projection, its
    edges (e1x, e1y, e2x, e2y), det (1 where degenerate) and whether it is non-degenerate."""
    e1x = x[t1, 0] - x[t0, 0]
    e1y = x[t1, 1] - x[t0, 1]
    e2x = x[t2, 0] - x[t0, 0]
    e2y = x[t2, 1] - x[t0, 1]
    det = e1x * e2y - e1y * e2x
    good = det > 1e-300
    if not good:
        det = 1.0
    dx = x[c, 0] - x[t0, 0]
    dy = x[c, 1] - x[t0, 1]
    l1 = (dx * e2y - dy * e2x) / det
    l2 = (e1x * dy - e1y * dx) / det
    return l1, l2, e1x, e1y, e2x, e2y, det, good


@_jit
def _score(x, c, tri, valid):
    l1, l2, _, _, _, _, _, good = _coords(x, c, tri[0], tri[1], tri[2])
    if not (valid and good):
        return -np.inf
    return min(min(1.0 - l1 - l2, l1), l2)


@_jit
def select_kernel(x, nodes, cands, valid, previous, has_previous, keep_tol, sel, best_score):
    """The candidate under each contact node.

    x : (N, 3) m; nodes : (C,) int64; cands : (C, M, 3) int64; valid : (C, M) bool;
    previous : (C,) int64 (used when ``has_previous``); keep_tol : barycentric units.
    Writes sel (C,) int64 and best_score (C,) float64 (the best min barycentric weight).
    """
    nc = nodes.shape[0]
    m = cands.shape[1]
    for r in range(nc):
        c = nodes[r]
        bi = 0
        bs = -np.inf
        for k in range(m):
            s = _score(x, c, cands[r, k], valid[r, k])
            if s > bs:
                bs = s
                bi = k
        if has_previous:
            pk = previous[r]
            if _score(x, c, cands[r, pk], valid[r, pk]) >= -keep_tol:
                bi = pk
        sel[r] = bi
        best_score[r] = bs


@_jit
def contact_kernel(x, nodes, cands, sel, offset, ka, bonded, order, g, data, slots, gaps):
    """Penalty ``ka pen^2 / 2`` of each contact node over its selected triangle.

    x : (N, 3) m; nodes : (C,) int64; cands : (C, M, 3) int64; sel : (C,) int64 selected
    candidate; offset : m; ka : (C,) N/m; bonded : two-sided; order : 0 / 1 / 2;
    g : (3N,) gradient, N (added into when order >= 1); data : (nnz + 1,) CSR data of the
    free-DOF Hessian (added into when order >= 2); slots : (C, M, 144) int64 CSR slot of
    entry (a, i, b, j) of the (node, triangle's 3 nodes) block, row-major; gaps : (C,) m
    written (the vertical gap minus the offset). Returns the energy, J.
    """
    nc = nodes.shape[0]
    energy = 0.0
    u = np.empty(12)
    dump = data.shape[0] - 1
    for r in range(nc):
        c = nodes[r]
        k = sel[r]
        t0 = cands[r, k, 0]
        t1 = cands[r, k, 1]
        t2 = cands[r, k, 2]
        l1, l2, e1x, e1y, e2x, e2y, det, _ = _coords(x, c, t0, t1, t2)
        w0 = 1.0 - l1 - l2
        z0 = x[t0, 2]
        z1 = x[t1, 2]
        z2 = x[t2, 2]
        dz1 = z1 - z0
        dz2 = z2 - z0
        sx = (dz1 * e2y - dz2 * e1y) / det
        sy = (dz2 * e1x - dz1 * e2x) / det
        h = w0 * z0 + l1 * z1 + l2 * z2
        gap = x[c, 2] - h - offset
        gaps[r] = gap
        if bonded:
            pen = -gap
            act = 1.0
        else:
            pen = max(-gap, 0.0)
            act = 1.0 if gap < 0.0 else 0.0
        energy += ka[r] * pen * pen
        if order < 1 or (act == 0.0 and pen == 0.0):
            continue
        # u = dg/dx of (node, t0, t1, t2): nv = (-sx, -sy, 1), then -w_k nv
        u[0] = -sx
        u[1] = -sy
        u[2] = 1.0
        for i in range(3):
            u[3 + i] = -w0 * u[i]
            u[6 + i] = -l1 * u[i]
            u[9 + i] = -l2 * u[i]
        f = ka[r] * pen
        g[3 * c] -= f * u[0]
        g[3 * c + 1] -= f * u[1]
        g[3 * c + 2] -= f * u[2]
        g[3 * t0] -= f * u[3]
        g[3 * t0 + 1] -= f * u[4]
        g[3 * t0 + 2] -= f * u[5]
        g[3 * t1] -= f * u[6]
        g[3 * t1 + 1] -= f * u[7]
        g[3 * t1 + 2] -= f * u[8]
        g[3 * t2] -= f * u[9]
        g[3 * t2 + 1] -= f * u[10]
        g[3 * t2 + 2] -= f * u[11]
        if order >= 2 and act > 0.0:
            s = ka[r] * act
            for a in range(12):
                for b in range(12):
                    q = slots[r, k, 12 * a + b]
                    if q < dump:
                        data[q] += s * (u[a] * u[b])
    return 0.5 * energy
