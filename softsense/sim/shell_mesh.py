"""Triangle-mesh utilities for the thin-shell core: topology, closed-mesh volume, test meshes.

Every mesh is a pair ``(vertices, faces)``: ``vertices (V, 3) float64, metres`` and
``faces (F, 3) int64`` vertex indices. A *closed* mesh is *outward oriented* when every face's
vertex order is counter-clockwise seen from outside, i.e. the right-hand normal
``(x1 - x0) x (x2 - x0)`` points out; then its enclosed volume is positive.

Volume by the divergence theorem: ``V = sum_f x0 . (x1 x x2) / 6``. Its gradient with respect
to a vertex is the sum over the vertex's faces of (area-weighted normal) / 3, and its Hessian
is made of 3x3 skew blocks (below). These hold for any closed surface, including one whose
faces partly belong to fixed rigid parts.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "ChamberMesh",
    "TriMesh",
    "mesh_volume",
    "mesh_volume_grad",
    "mesh_volume_hess_blocks",
    "edge_topology",
    "Hinges",
    "interior_hinges",
    "boundary_vertices",
    "is_closed_oriented",
    "tetrahedron_mesh",
    "cube_mesh",
    "icosphere_mesh",
    "cylinder_mesh",
    "disk_mesh",
    "grid_mesh",
    "point_location",
    "skew",
]



class ChamberMesh(NamedTuple):
    """Closed, consistently outward-oriented triangle mesh of one chamber's cavity surface
    (what the optics casts rays inside).

    vertices : (V, 3) float64, metres, robot frame
    faces : (F, 3) int64, vertex indices, counter-clockwise seen from outside (outward normals)
    part : (F,) int64 surface kind: 0 = deformable wall (bellows rubber, silicone sheet; may
        include zero-area faces along wall tops), >= 1 = rigid parts (PLA floor, walls, end caps;
        the joint uses 1 = bottom cap, 2 = top cap)
    """

    vertices: np.ndarray
    faces: np.ndarray
    part: np.ndarray

class TriMesh(NamedTuple):
    """A triangle mesh.

    vertices : (V, 3) float64, metres
    faces : (F, 3) int64, counter-clockwise seen from the side the normal points to
    """

    vertices: np.ndarray
    faces: np.ndarray


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices: skew(a) @ b = a x b."""
    z = np.zeros(v.shape[:-1])
    return np.stack([
        np.stack([z, -v[..., 2], v[..., 1]], -1),
        np.stack([v[..., 2], z, -v[..., 0]], -1),
        np.stack([-v[..., 1], v[..., 0], z], -1),
    ], -2)


def mesh_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume of a closed, outward-oriented mesh (m^3; negative if inward oriented).

    vertices : (V, 3) float64, metres; faces : (F, 3) int
    """
    x = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    return float(np.einsum("fi,fi->", x[:, 0], np.cross(x[:, 1], x[:, 2])) / 6.0)


def mesh_volume_grad(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) float64, m^2: dV/dx per vertex (sum over its faces of area-weighted normal / 3)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    x = v[f]
    g = np.zeros_like(v)
    # exact derivative of sum_f x0 . (x1 x x2) / 6: dV/dx0 = x1 x x2 / 6 (cyclic). Per vertex of a
    # closed mesh this equals the sum of its faces' area-weighted normals / 3 (the difference,
    # x0 x (x1 - x2) / 6 per face, telescopes to zero around the vertex's closed one-ring).
    np.add.at(g, f[:, 0], np.cross(x[:, 1], x[:, 2]) / 6.0)
    np.add.at(g, f[:, 1], np.cross(x[:, 2], x[:, 0]) / 6.0)
    np.add.at(g, f[:, 2], np.cross(x[:, 0], x[:, 1]) / 6.0)
    return g


def mesh_volume_hess_blocks(x: np.ndarray) -> np.ndarray:
    """Per-face Hessian of ``x0 . (x1 x x2) / 6``.

    x : (F, 3, 3) float64, metres, the three vertex positions of each face
    returns (F, 3, 3, 3, 3) float64, m: ``H[f, a, i, b, j] = d^2 V_f / dx_{a,i} dx_{b,j}``
    """
    s = skew(x) / 6.0  # (F, 3 vertices, 3, 3)
    h = np.zeros((x.shape[0], 3, 3, 3, 3))
    # d/dx1 (x1 x x2) = -skew(x2); blocks (a, b) = -skew(x_c) for (a, b, c) cyclic, +skew(x_c) anticyclic
    for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        h[:, a, :, b, :] = -s[:, c]
        h[:, b, :, a, :] = s[:, c]
    return h


def edge_topology(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Directed half-edges of a mesh.

    returns (half_edges (3F, 2) int64 [i, j] per face in order (0,1), (1,2), (2,0),
    opposite (3F,) int64: vertex of the face opposite each half-edge)
    """
    f = np.asarray(faces, dtype=np.int64)
    he = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    opp = np.concatenate([f[:, 2], f[:, 0], f[:, 1]])
    return he, opp


class Hinges(NamedTuple):
    """Interior edges shared by two consistently oriented faces.

    verts : (H, 4) int64 [x0, x1, x2, x3]: edge x0 -> x1 in face A = (x0, x1, x2); face B =
        (x1, x0, x3) holds the edge the other way
    faces : (H, 2) int64 indices of faces A and B
    """

    verts: np.ndarray
    faces: np.ndarray


def interior_hinges(faces: np.ndarray) -> Hinges:
    """Hinges of a consistently oriented, manifold triangle mesh (edges with two faces)."""
    f = np.asarray(faces, dtype=np.int64)
    nf = f.shape[0]
    he, opp = edge_topology(f)
    face_of = np.tile(np.arange(nf), 3)
    nv = int(f.max()) + 1 if f.size else 0
    key = he[:, 0] * nv + he[:, 1]
    rkey = he[:, 1] * nv + he[:, 0]
    order = np.argsort(key)
    pos = np.searchsorted(key[order], rkey)
    pos = np.minimum(pos, len(key) - 1)
    match = key[order][pos] == rkey
    idx_a = np.nonzero(match & (he[:, 0] < he[:, 1]))[0]
    idx_b = order[pos[idx_a]]
    verts = np.stack([he[idx_a, 0], he[idx_a, 1], opp[idx_a], opp[idx_b]], 1)
    return Hinges(verts, np.stack([face_of[idx_a], face_of[idx_b]], 1))


def boundary_vertices(faces: np.ndarray) -> np.ndarray:
    """Sorted unique vertex indices on boundary edges (edges with one face)."""
    f = np.asarray(faces, dtype=np.int64)
    he, _ = edge_topology(f)
    nv = int(f.max()) + 1
    key = he[:, 0] * nv + he[:, 1]
    rkey = he[:, 1] * nv + he[:, 0]
    lone = ~np.isin(key, rkey)
    return np.unique(he[lone])


def is_closed_oriented(faces: np.ndarray) -> bool:
    """True if every directed edge appears exactly once and its reverse exactly once."""
    f = np.asarray(faces, dtype=np.int64)
    he, _ = edge_topology(f)
    nv = int(f.max()) + 1
    key = he[:, 0] * nv + he[:, 1]
    rkey = he[:, 1] * nv + he[:, 0]
    if np.unique(key).size != key.size:
        return False
    return bool(np.all(np.isin(rkey, key)))


# ----------------------------------------------------------------------------- test meshes


def tetrahedron_mesh(a: float = 1.0) -> TriMesh:
    """Right tetrahedron with legs ``a`` on the axes (volume a^3 / 6), outward oriented."""
    v = np.array([[0, 0, 0], [a, 0, 0], [0, a, 0], [0, 0, a]], dtype=np.float64)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return TriMesh(v, f)


def cube_mesh(a: float = 1.0) -> TriMesh:
    """Axis-aligned cube [0, a]^3, 12 triangles, outward oriented (volume a^3)."""
    v = np.array([[i, j, k] for k in (0, 1) for j in (0, 1) for i in (0, 1)], dtype=np.float64) * a
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    f = []
    for q in quads:
        f += [(q[0], q[1], q[2]), (q[0], q[2], q[3])]
    return TriMesh(v, np.array(f))


def icosphere_mesh(radius: float = 1.0, subdivisions: int = 2) -> TriMesh:
    """Sphere by subdividing an icosahedron; vertices on the sphere, outward oriented."""
    t = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(subdivisions):
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = v[uniq].mean(axis=1)
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = inv.reshape(3, -1).T + len(v)  # midpoints of edges (01, 12, 20) per face
        v = np.concatenate([v, mid])
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        m01, m12, m20 = m[:, 0], m[:, 1], m[:, 2]
        f = np.concatenate([np.stack([a, m01, m20], 1), np.stack([b, m12, m01], 1),
                            np.stack([c, m20, m12], 1), np.stack([m01, m12, m20], 1)])
    return TriMesh(v * radius, f)


def cylinder_mesh(radius: float = 1.0, height: float = 1.0, n_around: int = 32, n_high: int = 4) -> TriMesh:
    """Closed cylinder (axis z, z in [0, height]) with fan caps, outward oriented."""
    ang = 2 * np.pi * np.arange(n_around) / n_around
    rings = [np.stack([radius * np.cos(ang), radius * np.sin(ang), np.full(n_around, z)], 1)
             for z in np.linspace(0, height, n_high + 1)]
    v = np.concatenate(rings + [np.array([[0, 0, 0.0], [0, 0, height]])])
    bot, top = len(v) - 2, len(v) - 1
    f = []
    for r in range(n_high):
        for i in range(n_around):
            a, b = r * n_around + i, r * n_around + (i + 1) % n_around
            c, d = a + n_around, b + n_around
            f += [(a, b, d), (a, d, c)]
    for i in range(n_around):
        f.append((bot, (i + 1) % n_around, i))
        o = n_high * n_around
        f.append((top, o + i, o + (i + 1) % n_around))
    return TriMesh(v, np.array(f))


def disk_mesh(radius: float = 1.0, n_rings: int = 8) -> TriMesh:
    """Flat disk in z = 0 of concentric rings (ring k has 6k nodes), normals +z.

    returns the mesh; the boundary ring is the last ``6 n_rings`` vertices.
    """
    pts = [np.zeros((1, 2))]
    for k in range(1, n_rings + 1):
        a = 2 * np.pi * np.arange(6 * k) / (6 * k)
        pts.append(radius * k / n_rings * np.stack([np.cos(a), np.sin(a)], 1))
    p = np.concatenate(pts)
    from scipy.spatial import Delaunay

    tri = Delaunay(p).simplices.astype(np.int64)
    e1 = p[tri[:, 1]] - p[tri[:, 0]]
    e2 = p[tri[:, 2]] - p[tri[:, 0]]
    cw = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    tri[cw] = tri[cw][:, [0, 2, 1]]
    return TriMesh(np.column_stack([p, np.zeros(len(p))]), tri)


def grid_mesh(x: np.ndarray, y: np.ndarray, pattern: str = "union_jack") -> TriMesh:
    """Flat structured mesh in z = 0 on the node grid ``x (nx,) x y (ny,)``, normals +z.

    Vertex ``j * nx + i`` is at ``(x[i], y[j], 0)``. ``pattern``: ``"union_jack"`` splits each
    cell along the diagonal pointing away from the grid centre (the mesh is then mirror
    symmetric about the central grid lines when ``nx``, ``ny`` are odd and x, y symmetric);
    ``"right"`` uses the same diagonal everywhere.
    """
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    nx, ny = len(x), len(y)
    X, Y = np.meshgrid(x, y)
    v = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1))
    i, j = i.ravel(), j.ravel()
    a = j * nx + i
    b, c, d = a + 1, a + nx + 1, a + nx  # a b / d c counter-clockwise
    if pattern == "right":
        flip = np.zeros(a.size, bool)
    elif pattern == "union_jack":
        cx = 0.5 * (x[i] + x[i + 1]) - 0.5 * (x[0] + x[-1])
        cy = 0.5 * (y[j] + y[j + 1]) - 0.5 * (y[0] + y[-1])
        flip = (cx * cy) < 0  # diagonal a-c along x = y in quadrants 1, 3; b-d in 2, 4
    else:
        raise ValueError(f"unknown pattern {pattern!r}")
    t1 = np.where(flip[:, None], np.stack([a, b, d], 1), np.stack([a, b, c], 1))
    t2 = np.where(flip[:, None], np.stack([b, c, d], 1), np.stack([a, c, d], 1))
    return TriMesh(v, np.concatenate([t1, t2]))


def point_location(vertices2d: np.ndarray, faces: np.ndarray, points2d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Containing triangle and barycentric weights of points in a flat 2D mesh.

    vertices2d : (V, 2) float64; faces : (F, 3); points2d : (P, 2)
    returns (face (P,) int64, weights (P, 3) float64); a point outside every face gets the face
    with the least negative weight (extrapolation).
    """
    x = np.asarray(vertices2d, float)[faces]  # (F, 3, 2)
    p = np.asarray(points2d, float)
    T = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]], -1)  # (F, 2, 2)
    Tinv = np.linalg.inv(T)
    d = p[:, None, :] - x[None, :, 0, :]  # (P, F, 2)
    l12 = np.einsum("fij,pfj->pfi", Tinv, d)
    w = np.concatenate([1 - l12.sum(-1, keepdims=True), l12], -1)  # (P, F, 3)
    score = w.min(-1)
    face = np.argmax(score, axis=1)
    return face, w[np.arange(len(p)), face]
