"""Parametric closed chamber meshes for tests and benchmarks (until and besides the simulator).

Every function returns a :class:`~softsense.optics.transport.ChamberMesh`: closed, outward
oriented, metres; ``part`` 0 = deformable wall, 1 = rigid parts. Seams between parts may
duplicate vertices (the surface is geometrically closed; ray casting does not need shared
vertices).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from softsense.errors import ConfigError
from softsense.optics.transport import ChamberMesh

__all__ = ["icosphere", "tube", "TubeGeometry", "heightfield_chamber", "box_chamber", "dome_chamber",
           "JointScene", "joint_scene", "membrane_scene",
           "signed_volume", "merge"]


def signed_volume(mesh: ChamberMesh) -> float:
    """Enclosed volume m^3 (positive for an outward-oriented closed mesh)."""
    v = np.asarray(mesh.vertices)
    f = np.asarray(mesh.faces)
    return float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0)


def merge(*meshes: ChamberMesh) -> ChamberMesh:
    """Concatenate meshes (vertices are not welded)."""
    vs, fs, ps, off = [], [], [], 0
    for m in meshes:
        vs.append(np.asarray(m.vertices, dtype=np.float64))
        fs.append(np.asarray(m.faces, dtype=np.int64) + off)
        ps.append(np.asarray(m.part, dtype=np.int64))
        off += len(m.vertices)
    return ChamberMesh(np.concatenate(vs), np.concatenate(fs), np.concatenate(ps))


def icosphere(radius: float, subdivisions: int = 3, center=(0.0, 0.0, 0.0), part: int = 0) -> ChamberMesh:
    """Subdivided icosahedron on a sphere (20 * 4^subdivisions faces), outward oriented."""
    t = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
                  [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=np.float64)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
                  [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
                  [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(int(subdivisions)):
        verts = list(v)
        cache: dict[tuple[int, int], int] = {}

        def mid(a: int, b: int) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        nf = []
        for a, b, c in f:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            nf += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        v = np.array(verts)
        f = np.array(nf, dtype=np.int64)
    return ChamberMesh(v * radius + np.asarray(center, dtype=np.float64), f, np.full(len(f), part, dtype=np.int64))


def _grid_faces(n_u: int, n_v: int, offset: int = 0, wrap_u: bool = False, flip: bool = False) -> np.ndarray:
    """Triangles of a (n_u, n_v) vertex grid (index u * n_v + v); u wraps around if wrap_u."""
    nu = n_u if wrap_u else n_u - 1
    out = []
    for i in range(nu):
        i2 = (i + 1) % n_u
        for j in range(n_v - 1):
            a, b, c, d = i * n_v + j, i2 * n_v + j, i2 * n_v + j + 1, i * n_v + j + 1
            out += [[a, b, c], [a, c, d]] if not flip else [[a, c, b], [a, d, c]]
    return np.asarray(out, dtype=np.int64) + offset


class TubeGeometry(NamedTuple):
    """A bent tube: mesh, and the 4x4 pose (robot frame) of its top end (z axis along the tube)."""

    mesh: ChamberMesh
    top_pose: np.ndarray


def tube(radius: float, length: float, bend: float = 0.0, bend_dir: float = 0.0, *, n_around: int = 24,
         n_along: int = 16, corrugation: float = 0.0, n_folds: int = 0, base=(0.0, 0.0, 0.0)) -> TubeGeometry:
    """A closed constant-curvature tube (a bellows-like chamber) along +z from ``base``.

    radius m; length m (arc length of the centreline); bend rad (total bend angle); bend_dir rad
    (direction of the bend in the xy plane, 0 = towards +x); corrugation m (radial amplitude of
    ``n_folds`` sinusoidal folds). Wall = part 0, the two end caps = part 1 (fan-triangulated).
    """
    if radius <= 0 or length <= 0 or n_around < 3 or n_along < 1:
        raise ConfigError("tube needs radius > 0, length > 0, n_around >= 3, n_along >= 1")
    s = np.linspace(0.0, length, n_along + 1)
    phi = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    cb, sb = np.cos(bend_dir), np.sin(bend_dir)
    e_b = np.array([cb, sb, 0.0])  # bend direction
    e_n = np.array([-sb, cb, 0.0])  # bend-plane normal
    poses = []
    for si in s:
        ang = bend * si / length
        if abs(bend) < 1e-12:
            c = np.array([0.0, 0.0, si])
        else:
            rho = length / bend
            c = e_b * rho * (1 - np.cos(ang)) + np.array([0, 0, 1.0]) * rho * np.sin(ang)
        # rotation by ang about the bend-plane normal (no twist about z)
        K_ = np.array([[0, -e_n[2], e_n[1]], [e_n[2], 0, -e_n[0]], [-e_n[1], e_n[0], 0]])
        T = np.eye(4)
        T[:3, :3] = np.eye(3) + np.sin(ang) * K_ + (1 - np.cos(ang)) * K_ @ K_
        T[:3, 3] = c + np.asarray(base, dtype=np.float64)
        poses.append(T)
    ring_r = radius + (corrugation * np.sin(np.pi * n_folds * s / length) if n_folds else 0.0 * s)
    # ring points in each local frame (x', y' = first two columns): counter-clockwise about the tangent
    wall = np.array([[P[:3, 3] + r * (np.cos(p) * P[:3, 0] + np.sin(p) * P[:3, 1]) for i, (P, r) in enumerate(zip(poses, ring_r))]
                     for p in phi])  # (n_around, n_along + 1, 3)
    # swap to a (u = around, v = along) grid; normal (d/du x d/dv) points outward for ccw u
    V = wall.reshape(-1, 3)
    f_wall = _grid_faces(n_around, n_along + 1, wrap_u=True)
    nv = n_around * (n_along + 1)
    idx_bot = np.arange(n_around) * (n_along + 1)
    idx_top = idx_bot + n_along
    cb_i, ct_i = nv, nv + 1
    V = np.concatenate([V, poses[0][None, :3, 3], poses[-1][None, :3, 3]])
    nxt = np.roll(np.arange(n_around), -1)
    f_bot = np.stack([np.full(n_around, cb_i), idx_bot[nxt], idx_bot], axis=1)
    f_top = np.stack([np.full(n_around, ct_i), idx_top, idx_top[nxt]], axis=1)
    F = np.concatenate([f_wall, f_bot, f_top])
    part = np.concatenate([np.zeros(len(f_wall)), np.ones(2 * n_around)]).astype(np.int64)
    mesh = ChamberMesh(V, F, part)
    if signed_volume(mesh) < 0:  # construction convention guard
        mesh = ChamberMesh(V, F[:, ::-1].copy(), part)
    return TubeGeometry(mesh, poses[-1])


def heightfield_chamber(wx: float, wy: float, height: Callable[[np.ndarray, np.ndarray], np.ndarray], *,
                        n: int = 12, n_side: int = 3, wall_part: int = 0, rigid_part: int = 1,
                        center=(0.0, 0.0, 0.0)) -> ChamberMesh:
    """A chamber over a rectangular floor: floor z = 0 and vertical sides (rigid part), roof
    z = height(x, y) > 0 (wall part), x in [-wx/2, wx/2], y in [-wy/2, wy/2] around ``center``.

    height : vectorised callable (x, y) m -> z m (relative to the floor).
    """
    xs = np.linspace(-wx / 2, wx / 2, n + 1)
    ys = np.linspace(-wy / 2, wy / 2, n + 1)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    Z = np.asarray(height(X, Y), dtype=np.float64) * np.ones_like(X)
    if np.any(Z <= 0):
        raise ConfigError("heightfield chamber needs height > 0 everywhere")
    c = np.asarray(center, dtype=np.float64)
    roof = np.stack([X, Y, Z], axis=-1).reshape(-1, 3)
    floor = np.stack([X, Y, np.zeros_like(X)], axis=-1).reshape(-1, 3)
    f_roof = _grid_faces(n + 1, n + 1)  # (x, y) order: normal +z (outward)
    f_floor = _grid_faces(n + 1, n + 1, offset=len(roof), flip=True)
    verts = [roof, floor]
    faces = [f_roof, f_floor]
    parts = [np.full(len(f_roof), wall_part), np.full(len(f_floor), rigid_part)]
    # perimeter, counter-clockwise seen from +z
    per = [(i, 0) for i in range(n)] + [(n, j) for j in range(n)] + [(i, n) for i in range(n, 0, -1)] + [(0, j) for j in range(n, 0, -1)]
    off = len(roof) + len(floor)
    side = []
    for (i, j) in per:
        top = Z[i, j]
        for k in range(n_side + 1):
            side.append([X[i, j], Y[i, j], top * k / n_side])
    side = np.asarray(side)
    f_side = _grid_faces(len(per), n_side + 1, offset=off, wrap_u=True)
    verts.append(side)
    faces.append(f_side)
    parts.append(np.full(len(f_side), rigid_part))
    mesh = ChamberMesh(np.concatenate(verts) + c, np.concatenate(faces), np.concatenate(parts).astype(np.int64))
    # orientation check of the side band (the grid order decides it): flip if inward
    cen = mesh.vertices[mesh.faces[off_face := len(f_roof) + len(f_floor)]].mean(axis=0)
    a, b, cc = mesh.vertices[mesh.faces[off_face]]
    nrm = np.cross(b - a, cc - a)
    if np.dot(nrm, cen - (c + np.array([0, 0, cen[2] - c[2]]))) < 0:
        fs = mesh.faces.copy()
        fs[off_face:] = fs[off_face:, ::-1]
        mesh = ChamberMesh(mesh.vertices, fs, mesh.part)
    return mesh


def box_chamber(wx: float, wy: float, h: float, **kw) -> ChamberMesh:
    """A box with a flat lid (wall part) at height h above its floor."""
    return heightfield_chamber(wx, wy, lambda x, y: np.full_like(x, h), **kw)


def dome_chamber(wx: float, wy: float, h_edge: float, bulge: float, **kw) -> ChamberMesh:
    """A box whose lid bulges by ``bulge`` m at the centre (cosine-squared dome, h_edge at the rim)."""
    def hf(x, y):
        return h_edge + bulge * np.cos(np.pi * x / wx) ** 2 * np.cos(np.pi * y / wy) ** 2
    return heightfield_chamber(wx, wy, hf, **kw)


class JointScene(NamedTuple):
    """meshes : one tube per bellows (robot frame); top_pose : (4, 4) pose of the top frame."""

    meshes: list
    top_pose: np.ndarray


def joint_scene(length: float = 0.05, bend: float = 0.0, bend_dir: float = 0.0, *, radius: float = 0.015,
                centre_radius: float = 0.025, angles_deg=(90.0, 210.0, 330.0), **tube_kw) -> JointScene:
    """Three constant-curvature bellows between a fixed bottom frame (z = 0) and a top frame.

    length m : arc length of the joint's central axis; bend rad, bend_dir rad : as ``tube``.
    Bellows i sits at ``centre_radius`` m, ``angles_deg[i]``; its length follows the common
    curvature (l_i = length - bend * offset along the bend direction), so every tube ends on
    the same top frame.
    """
    e_b = np.array([np.cos(bend_dir), np.sin(bend_dir), 0.0])
    axis = tube(radius, length, bend, bend_dir, n_around=4, n_along=1)
    meshes = []
    for a in np.deg2rad(np.asarray(angles_deg, dtype=np.float64)):
        c = centre_radius * np.array([np.cos(a), np.sin(a), 0.0])
        li = length - bend * float(c @ e_b)
        if li <= 0:
            raise ConfigError("bend too large for this joint length")
        meshes.append(tube(radius, li, bend, bend_dir, base=c, **tube_kw).mesh)
    return JointScene(meshes, axis.top_pose)


def membrane_scene(bulges=(0.0, 0.0, 0.0, 0.0), *, floor_depth: float = 0.025, width: float = 0.07,
                   pitch: float = 0.07, n: int = 12, n_side: int = 3) -> list:
    """Four module chambers (2 x 2, counter-clockwise from (-x, -y)): floors at z = -floor_depth,
    sheet at z = 0 on the rim, bulging up by ``bulges[k]`` m at module k's centre."""
    out = []
    for (sx, sy), b in zip([(-1, -1), (1, -1), (1, 1), (-1, 1)], bulges):
        c = (sx * pitch / 2, sy * pitch / 2, -floor_depth)
        out.append(dome_chamber(width, width, floor_depth, float(b), n=n, n_side=n_side, center=c))
    return out
