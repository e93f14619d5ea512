"""Two-body surface contact of the shell model: gradient by finite differences, Hessian,
numba/numpy parity, selection, penetration of a flat sheet pressed onto a rigid one."""

from __future__ import annotations

import numpy as np
import pytest

from softsense.errors import ConfigError
from softsense.sim.shell import (ShellInputs, SolverOptions, Yeoh, make_shell_model, shell_energy, shell_rest_state,
                                 shell_step, surface_gaps, surface_selection)
from softsense.sim.shell_mesh import grid_mesh

GAP = 1e-3


def _two_sheets(bonded=False, n=4, fix_lower=False):
    """An upper sheet (nodes 0 .. (n+1)^2-1, clamped at its edge) resting GAP above a lower
    sheet (clamped at its edge; fully fixed with fix_lower), both 40 x 40 mm; every free upper
    node may lie over any lower triangle."""
    g = np.linspace(-0.02, 0.02, n + 1)
    m = grid_mesh(g, g, "union_jack")
    nv = len(m.vertices)
    up = m.vertices.copy()
    up[:, 2] = GAP
    rest = np.concatenate([up, m.vertices])
    tris = np.concatenate([m.faces, m.faces + nv])
    edge = (np.abs(np.abs(m.vertices[:, 0]) - 0.02) < 1e-12) | (np.abs(np.abs(m.vertices[:, 1]) - 0.02) < 1e-12)
    fixed = np.zeros((2 * nv, 3), bool)
    fixed[:nv][edge] = True
    fixed[nv:][np.ones(nv, bool) if fix_lower else edge] = True
    cnodes = np.nonzero(~edge)[0]
    cand = np.repeat((m.faces + nv)[None], len(cnodes), axis=0)
    model = make_shell_model(rest, tris, thickness=1e-3, material=Yeoh(1.1e5, 1.2e4, 200.0), bending_scale=1.0,
                             fixed=fixed, prestretch=1.02, contact_nodes=cnodes, contact_candidates=cand,
                             contact_offset=GAP, surface_stiffness=5e7, surface_bonded=bonded)
    return model, nv


def _pressed_state(model, nv, seed):
    """Lower sheet bulged up, upper sheet partly pushed into it, noise everywhere free."""
    rng = np.random.default_rng(seed)
    x = model.rest.copy()
    r2 = (x[:, 0] ** 2 + x[:, 1] ** 2) / 0.02**2
    bump = 3e-3 * np.clip(1 - r2, 0, None)
    x[nv:, 2] += bump[nv:]
    x[:nv, 2] += bump[:nv] + rng.uniform(-4e-4, 4e-4, nv)
    free = ~model.fixed
    x[free] += rng.normal(scale=2e-4, size=free.sum())
    return x


@pytest.mark.parametrize("bonded", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_contact_gradient_fd_and_gauss_newton_hessian(bonded, seed):
    model, nv = _two_sheets(bonded)
    x = _pressed_state(model, nv, seed)
    gaps = surface_gaps(model, x)
    assert (gaps < -1e-5).sum() >= 2 and (gaps > 1e-5).sum() >= 2  # some nodes in contact, some not
    sel = surface_selection(model, x)
    free = np.nonzero(~model.fixed.ravel())[0]

    def f(xx, order=1):
        return shell_energy(model, xx, np.zeros(0), order=order, backend="numpy", contact_selection=sel)

    t = f(x, 2)
    rng = np.random.default_rng(seed)
    gs = np.abs(t.grad.ravel()[free]).max()
    H = t.hess.toarray()
    eps = 1e-8
    for i in rng.choice(len(free), 12, replace=False):
        d = free[i]
        xp, xm = x.ravel().copy(), x.ravel().copy()
        xp[d] += eps
        xm[d] -= eps
        tp, tm = f(xp.reshape(x.shape)), f(xm.reshape(x.shape))
        assert (tp.energy - tm.energy) / (2 * eps) == pytest.approx(t.grad.ravel()[d], abs=1e-6 * gs)
        # Gauss-Newton Hessian of the contact term: exact up to penetration / cell size
        fd = (tp.grad.ravel()[free] - tm.grad.ravel()[free]) / (2 * eps)
        np.testing.assert_allclose(H[i], fd, atol=0.05 * np.abs(H).max())
    np.testing.assert_allclose(H, H.T, atol=1e-9 * np.abs(H).max())


def test_contact_numba_matches_numpy():
    pytest.importorskip("numba")
    model, nv = _two_sheets(False)
    x = _pressed_state(model, nv, 3)
    a = shell_energy(model, x, np.zeros(0), backend="numba")
    b = shell_energy(model, x, np.zeros(0), backend="numpy")
    assert a.energy == pytest.approx(b.energy, rel=1e-10)
    np.testing.assert_allclose(a.grad, b.grad, atol=1e-10 * np.abs(b.grad).max())
    np.testing.assert_allclose(a.hess.toarray(), b.hess.toarray(), atol=1e-10 * np.abs(b.hess.data).max())


def test_selection_is_the_triangle_under_the_node_and_sticky():
    model, nv = _two_sheets(False)
    x = _pressed_state(model, nv, 0)
    sel = surface_selection(model, x)
    cand = model.sc_cands[np.arange(len(sel)), sel]
    p = x[cand][:, :, :2]
    q = x[model.sc_nodes, :2]
    # barycentric weights of q in its triangle are all >= 0 (inside; the sheets cover each other)
    T = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]], -1)
    l = np.linalg.solve(T, (q - p[:, 0])[..., None])[..., 0]
    w = np.column_stack([1 - l.sum(1), l])
    assert w.min() >= -1e-9
    # the rest state puts the upper nodes exactly on lower vertices: a tie; with `previous` kept
    prev = surface_selection(model, model.rest)
    again = surface_selection(model, model.rest + 1e-12, prev)
    np.testing.assert_array_equal(again, prev)


def test_pressed_sheet_penetrates_by_pressure_over_stiffness():
    """A uniform pressure on the upper sheet (as a nodal force) over a rigid flat lower sheet:
    the penetration is p / k (the penalty's tolerance), the sheet stays flat."""
    model, nv = _two_sheets(False, n=6, fix_lower=True)
    p = 2e3
    f = np.zeros_like(model.rest)
    f[:nv, 2] = -p * model.node_area[:nv]
    st = shell_rest_state(model)
    r = shell_step(model, st, ShellInputs(np.zeros(0), forces=f), SolverOptions(rtol_force=1e-8))
    assert r.converged
    pen = -surface_gaps(model, r.state.x)
    np.testing.assert_allclose(pen, p / 5e7, rtol=0.04)  # (nodes next to the clamped edge carry a little less)


def test_contact_validation():
    g = np.linspace(0, 1e-2, 3)
    m = grid_mesh(g, g)
    with pytest.raises(ConfigError):  # a node on its own candidate triangle
        make_shell_model(m.vertices, m.faces, thickness=1e-3, material=Yeoh(1e5), contact_nodes=[0],
                         contact_candidates=[m.faces[:1]], surface_stiffness=1e7)
    with pytest.raises(ConfigError):  # needs a stiffness
        make_shell_model(m.vertices, m.faces, thickness=1e-3, material=Yeoh(1e5), contact_nodes=[4],
                         contact_candidates=[m.faces[:1]], surface_stiffness=0.0)
    with pytest.raises(ConfigError):  # no valid candidate
        make_shell_model(m.vertices, m.faces, thickness=1e-3, material=Yeoh(1e5), contact_nodes=[4],
                         contact_candidates=[[[-1, -1, -1]]], surface_stiffness=1e7)


def _padded_sheets(bonded, seed):
    """As _two_sheets, but each node gets a random subset of the lower triangles (the rest -1
    padding) and a few lower triangles are folded over (degenerate / inverted in (x, y))."""
    full, nv = _two_sheets(bonded)
    rng = np.random.default_rng(seed)
    cand = full.sc_cands.copy()
    keep = rng.random(cand.shape[:2]) < 0.4
    keep[np.arange(len(keep)), rng.integers(0, cand.shape[1], len(keep))] = True
    cand[~keep] = -1
    model = make_shell_model(full.rest, full.triangles, thickness=1e-3, material=full.material, bending_scale=1.0,
                             fixed=full.fixed, prestretch=1.02, contact_nodes=full.sc_nodes, contact_candidates=cand,
                             contact_offset=GAP, surface_stiffness=5e7, surface_bonded=bonded)
    x = _pressed_state(model, nv, seed)
    lower = np.arange(nv, 2 * nv)
    x[lower[rng.choice(nv, 3, replace=False)], :2] += 0.012 * rng.normal(size=(3, 2))  # fold some triangles
    return model, x


@pytest.mark.parametrize("bonded", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_contact_kernels_match_numpy_reference(bonded, seed):
    """The numba selection / inside / contact terms (softsense.sim._contact_kernels) against
    the numpy reference, with padded candidates, degenerate triangles and a kept selection."""
    pytest.importorskip("numba")
    from softsense.sim.shell import surface_inside

    model, x = _padded_sheets(bonded, seed)
    sel_a = surface_selection(model, x, backend="numba")
    sel_b = surface_selection(model, x, backend="numpy")
    np.testing.assert_array_equal(sel_a, sel_b)
    rng = np.random.default_rng(seed)
    prev = rng.integers(0, model.sc_cands.shape[1], len(sel_a))
    for tol in (1e-6, 0.3):
        np.testing.assert_array_equal(surface_selection(model, x, prev, tol, backend="numba"),
                                      surface_selection(model, x, prev, tol, backend="numpy"))
    np.testing.assert_array_equal(surface_inside(model, x, backend="numba"), surface_inside(model, x, backend="numpy"))
    for sel in (None, prev):
        for order in (0, 1, 2):
            a = shell_energy(model, x, np.zeros(0), order=order, backend="numba", contact_selection=sel)
            b = shell_energy(model, x, np.zeros(0), order=order, backend="numpy", contact_selection=sel)
            assert a.energy == pytest.approx(b.energy, rel=1e-12)
            np.testing.assert_allclose(a.grad, b.grad, rtol=0, atol=1e-12 * np.abs(b.grad).max())
            if order == 2:
                np.testing.assert_allclose(a.hess.data, b.hess.data, rtol=0, atol=1e-12 * np.abs(b.hess.data).max())
                np.testing.assert_array_equal(a.hess.indices, b.hess.indices)
