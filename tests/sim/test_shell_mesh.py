"""Closed-mesh volume, its derivatives, and mesh topology helpers."""

from __future__ import annotations

import numpy as np
import pytest

from softsense.sim.shell_mesh import (
    boundary_vertices,
    cube_mesh,
    cylinder_mesh,
    disk_mesh,
    grid_mesh,
    icosphere_mesh,
    interior_hinges,
    is_closed_oriented,
    mesh_volume,
    mesh_volume_grad,
    mesh_volume_hess_blocks,
    point_location,
    tetrahedron_mesh,
)


def test_polyhedra_volume_exact():
    assert mesh_volume(*cube_mesh(0.3)) == pytest.approx(0.027, rel=1e-14)
    assert mesh_volume(*tetrahedron_mesh(0.2)) == pytest.approx(0.2**3 / 6, rel=1e-14)
    # translation and rotation invariance
    v, f = cube_mesh(0.3)
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    assert mesh_volume(v @ q.T + [1.0, -2.0, 3.0], f) == pytest.approx(0.027, rel=1e-12)
    # inward orientation flips the sign
    assert mesh_volume(v, f[:, ::-1]) == pytest.approx(-0.027, rel=1e-14)


def test_sphere_volume_converges():
    exact = 4 / 3 * np.pi * 0.05**3
    errs = [abs(mesh_volume(*icosphere_mesh(0.05, s)) - exact) / exact for s in range(1, 5)]
    assert errs[-1] < 3e-3
    ratios = [errs[i] / errs[i + 1] for i in range(len(errs) - 1)]
    assert all(3.5 < r < 4.5 for r in ratios[1:])  # second order in the edge length


def test_cylinder_volume_converges():
    r, h = 0.02, 0.05
    exact = np.pi * r**2 * h
    errs = [abs(mesh_volume(*cylinder_mesh(r, h, n, 3)) - exact) / exact for n in (16, 32, 64, 128)]
    assert errs[-1] < 1e-3
    assert all(3.9 < errs[i] / errs[i + 1] < 4.1 for i in range(3))
    # the polygonal prism is exact: V = (n/2) r^2 sin(2 pi / n) h
    n = 16
    assert mesh_volume(*cylinder_mesh(r, h, n, 3)) == pytest.approx(n / 2 * r**2 * np.sin(2 * np.pi / n) * h, rel=1e-12)


def _perturbed_sphere(seed=1):
    v, f = icosphere_mesh(0.04, 1)
    rng = np.random.default_rng(seed)
    return v + rng.normal(scale=3e-3, size=v.shape), f


def test_volume_gradient_matches_finite_differences():
    v, f = _perturbed_sphere()
    g = mesh_volume_grad(v, f)
    eps = 1e-7
    fd = np.zeros_like(v)
    for i in range(v.shape[0]):
        for k in range(3):
            vp, vm = v.copy(), v.copy()
            vp[i, k] += eps
            vm[i, k] -= eps
            fd[i, k] = (mesh_volume(vp, f) - mesh_volume(vm, f)) / (2 * eps)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-12)


def test_volume_gradient_is_area_weighted_normal_over_three():
    v, f = _perturbed_sphere(2)
    x = v[f]
    an = 0.5 * np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])  # area-weighted normals
    ref = np.zeros_like(v)
    for k in range(3):
        np.add.at(ref, f[:, k], an / 3)
    np.testing.assert_allclose(mesh_volume_grad(v, f), ref, atol=1e-15)


def test_volume_hessian_matches_finite_differences():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(5, 3, 3))
    h = mesh_volume_hess_blocks(x)

    def grad(xf):
        return np.stack([np.cross(xf[:, 1], xf[:, 2]), np.cross(xf[:, 2], xf[:, 0]), np.cross(xf[:, 0], xf[:, 1])], 1) / 6

    eps = 1e-6
    for a in range(3):
        for i in range(3):
            xp, xm = x.copy(), x.copy()
            xp[:, a, i] += eps
            xm[:, a, i] -= eps
            fd = (grad(xp) - grad(xm)) / (2 * eps)  # (F, b, j)
            np.testing.assert_allclose(h[:, :, :, a, i], fd, atol=1e-9)
    np.testing.assert_allclose(h, np.transpose(h, (0, 3, 4, 1, 2)), atol=0)


def test_topology_helpers():
    for m in (cube_mesh(), tetrahedron_mesh(), icosphere_mesh(1.0, 2), cylinder_mesh(1, 1, 12, 3)):
        assert is_closed_oriented(m.faces)
        nf = len(m.faces)
        assert len(interior_hinges(m.faces).verts) == 3 * nf // 2  # closed: every edge is a hinge
    v, f = grid_mesh(np.linspace(-1, 1, 5), np.linspace(-1, 1, 5))
    assert not is_closed_oriented(f)
    assert len(boundary_vertices(f)) == 16
    # consistent +z normals, mirror symmetric union-jack pattern
    x = v[f]
    nz = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])[:, 2]
    assert np.all(nz > 0)
    key = lambda p: {tuple(sorted(map(tuple, np.round(p[t] * 1e6).astype(int)))) for t in f}  # noqa: E731
    assert key(v) == key(v * [-1, 1, 1]) == key(v * [1, -1, 1]) == key(v[:, [1, 0, 2]])
    d = disk_mesh(1.0, 4)
    xd = d.vertices[d.faces]
    assert np.all(np.cross(xd[:, 1] - xd[:, 0], xd[:, 2] - xd[:, 0])[:, 2] > 0)
    assert np.allclose(np.linalg.norm(d.vertices[-24:, :2], axis=1), 1.0)


def test_point_location_reproduces_linear_fields():
    v, f = grid_mesh(np.linspace(0, 1, 6), np.linspace(0, 2, 7), "right")
    rng = np.random.default_rng(4)
    pts = rng.uniform([0, 0], [1, 2], size=(40, 2))
    face, w = point_location(v[:, :2], f, pts)
    assert np.all(w >= -1e-12)
    np.testing.assert_allclose(np.einsum("pk,pki->pi", w, v[f[face]][:, :, :2]), pts, atol=1e-12)
