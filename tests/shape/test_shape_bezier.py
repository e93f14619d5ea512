"""Bézier basis, evaluation and least-squares fitting."""

from __future__ import annotations

from math import comb

import numpy as np
import pytest

from softsense.errors import FitError
from softsense.shape import (bernstein, bezier_basis, bezier_evaluate, bezier_grid, fit_bezier,
                             fit_bezier_batch, grid_basis, uv_from_planar)


def grid_uv(rows=7, cols=7):
    u, v = np.meshgrid(np.linspace(0, 1, cols), np.linspace(0, 1, rows), indexing="xy")
    return np.stack([u.ravel(), v.ravel()], axis=1)


def naive_surface(ctrl, u, v):
    """Reference: the double sum of the paper's equation, point by point."""
    m, n = ctrl.shape[0] - 1, ctrl.shape[1] - 1
    p = np.zeros(3)
    for i in range(m + 1):
        for j in range(n + 1):
            p += comb(m, i) * u**i * (1 - u) ** (m - i) * comb(n, j) * v**j * (1 - v) ** (n - j) * ctrl[i, j]
    return p


def test_bernstein_closed_forms_partition_of_unity_nonnegative():
    assert np.allclose(bernstein(2, np.array([0.5])), [[0.25, 0.5, 0.25]])
    assert np.allclose(bernstein(3, np.array([0.0, 1.0])), [[1, 0, 0, 0], [0, 0, 0, 1]])
    assert np.allclose(bernstein(0, np.array([0.3])), [[1.0]])
    t = np.linspace(0, 1, 101)
    for d in range(8):
        B = bernstein(d, t)
        assert B.shape == (101, d + 1)
        assert np.allclose(B.sum(1), 1.0, atol=1e-14)
        assert (B >= 0).all()
    uv = np.random.default_rng(0).random((200, 2))
    for shape in [(5, 5), (4, 6), (1, 3)]:
        B = bezier_basis(uv, shape)
        assert B.shape == (200, shape[0] * shape[1])
        assert np.allclose(B.sum(1), 1.0, atol=1e-14) and (B >= 0).all()


def test_evaluate_matches_double_sum_and_row_major_layout():
    rng = np.random.default_rng(1)
    ctrl = rng.normal(size=(4, 6, 3))
    uv = rng.random((25, 2))
    p = bezier_evaluate(ctrl, uv)
    ref = np.array([naive_surface(ctrl, u, v) for u, v in uv])
    assert np.abs(p - ref).max() < 1e-12
    B = bezier_basis(uv, (4, 6))
    assert np.allclose(B[:, 2 * 6 + 5], bernstein(3, uv[:, 0])[:, 2] * bernstein(5, uv[:, 1])[:, 5])
    # batch form; corners interpolate the corner control points
    stack = np.stack([ctrl, 2 * ctrl])
    assert np.allclose(bezier_evaluate(stack, uv), np.stack([p, 2 * p]))
    corners = bezier_evaluate(ctrl, np.array([[0, 0], [1, 0], [0, 1], [1, 1.0]]))
    assert np.allclose(corners, [ctrl[0, 0], ctrl[-1, 0], ctrl[0, -1], ctrl[-1, -1]])


def test_grid_is_one_matmul_with_precomputed_basis():
    rng = np.random.default_rng(2)
    ctrl = rng.normal(size=(5, 5, 3))
    basis = grid_basis((5, 5), (30, 30))
    assert basis.shape == (900, 25)
    g = bezier_grid(ctrl, (30, 30), basis=basis)
    assert g.shape == (30, 30, 3)
    a, b = 7, 22
    assert np.allclose(g[a, b], naive_surface(ctrl, a / 29, b / 29))
    assert np.allclose(bezier_grid(ctrl), g)
    assert bezier_grid(np.stack([ctrl] * 3), (30, 30), basis=basis).shape == (3, 30, 30, 3)
    g2 = bezier_grid(ctrl, (10, 20))
    assert g2.shape == (10, 20, 3)
    assert np.allclose(g2[9, 0], ctrl[-1, 0])


def test_same_degree_surface_recovered_exactly():
    rng = np.random.default_rng(3)
    uv = grid_uv()
    for shape in [(5, 5), (4, 4), (6, 6), (3, 5)]:
        ctrl = rng.normal(scale=0.05, size=shape + (3,))
        fit = fit_bezier(bezier_evaluate(ctrl, uv), uv, shape)
        assert np.abs(fit.ctrl - ctrl).max() < 1e-10
        assert fit.rms < 1e-10 and fit.max_error < 1e-10 and fit.n_used == 49


def test_error_does_not_increase_with_more_control_points():
    uv = grid_uv()
    x, y = 0.12 * (uv[:, 0] - 0.5), 0.12 * (uv[:, 1] - 0.5)
    z = 0.02 * np.exp(-((x - 0.01) ** 2 + (y + 0.015) ** 2) / (2 * 0.025**2)) + 0.003 * np.sin(40 * x)
    pts = np.stack([x, y, z], axis=1)
    rms = [fit_bezier(pts, uv, (k, k)).rms for k in (4, 5, 6)]
    assert rms[0] >= rms[1] >= rms[2]
    assert rms[2] > 0
    assert rms[0] > 1.2 * rms[2]       # the bump is not polynomial: more control points do help


def test_fit_matches_independent_lstsq_and_residual_stats():
    rng = np.random.default_rng(4)
    uv = grid_uv()
    pts = rng.normal(scale=0.01, size=(49, 3))
    fit = fit_bezier(pts, uv, (5, 5))
    B = np.array([[comb(4, i) * u**i * (1 - u) ** (4 - i) * comb(4, j) * v**j * (1 - v) ** (4 - j)
                   for i in range(5) for j in range(5)] for u, v in uv])
    ref = np.linalg.lstsq(B, pts, rcond=None)[0].reshape(5, 5, 3)
    assert np.abs(fit.ctrl - ref).max() < 1e-10
    d = np.linalg.norm(bezier_evaluate(fit.ctrl, uv) - pts, axis=1)
    assert fit.rms == pytest.approx(np.sqrt((d**2).mean()))
    assert fit.max_error == pytest.approx(d.max())


def test_missing_markers_and_errors():
    rng = np.random.default_rng(5)
    uv = grid_uv()
    ctrl = rng.normal(size=(5, 5, 3))
    pts = bezier_evaluate(ctrl, uv)
    pts[[0, 10, 33]] = np.nan
    fit = fit_bezier(pts, uv)
    assert fit.n_used == 46 and np.abs(fit.ctrl - ctrl).max() < 1e-9
    few = pts.copy()
    few[:30] = np.nan
    with pytest.raises(FitError, match="at least 25"):
        fit_bezier(few, uv)
    # 28 markers but on only 4 distinct u values: a quartic in u is not determined
    cols = np.isin(np.round(uv[:, 0] * 6).astype(int), [0, 2, 4, 6])
    sub = np.where(cols[:, None], bezier_evaluate(ctrl, uv), np.nan)
    with pytest.raises(FitError, match="rank"):
        fit_bezier(sub, uv)


def test_batch_equals_single_grouped_by_missing_pattern():
    rng = np.random.default_rng(6)
    uv = grid_uv()
    T = 30
    ctrl = rng.normal(scale=0.03, size=(T, 5, 5, 3))
    pts = bezier_evaluate(ctrl, uv) + rng.normal(scale=1e-3, size=(T, 49, 3))
    pts[3, 5] = np.nan
    pts[4, 5] = np.nan                     # same pattern as frame 3
    pts[9, [1, 2, 40]] = np.nan
    pts[12, :30] = np.nan                  # too few: not ok
    out = fit_bezier_batch(pts, uv, (5, 5))
    assert out.ctrl.shape == (T, 5, 5, 3)
    assert not out.ok[12] and np.isnan(out.ctrl[12]).all() and np.isnan(out.rms[12])
    assert out.ok.sum() == T - 1
    assert out.n_used[9] == 46 and out.n_used[12] == 19
    for k in np.flatnonzero(out.ok):
        f = fit_bezier(pts[k], uv, (5, 5))
        assert np.abs(out.ctrl[k] - f.ctrl).max() < 1e-10
        assert out.rms[k] == pytest.approx(f.rms, rel=1e-9)
        assert out.max_error[k] == pytest.approx(f.max_error, rel=1e-9)


def test_uv_from_planar():
    uv = uv_from_planar(np.array([[-0.06, -0.06], [0.06, 0.0], [0.0, 0.06]]), (-0.06, 0.06, -0.06, 0.06))
    assert np.allclose(uv, [[0, 0], [1, 0.5], [0.5, 1]])
    with pytest.raises(ValueError):
        uv_from_planar(np.zeros((1, 2)), (0, 0, 0, 1))
