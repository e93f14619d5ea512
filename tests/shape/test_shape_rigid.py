"""Horn's quaternion rigid fit against closed forms and an independent SVD (Kabsch) reference."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from softsense.errors import FitError
from softsense.shape import fit_rigid, fit_rigid_batch


def kabsch(src, dst, w=None, fix_reflection=True):
    """Independent reference: weighted SVD solution (Arun 1987; Umeyama's sign correction)."""
    w = np.ones(len(src)) if w is None else np.asarray(w, float)
    cs = (w[:, None] * src).sum(0) / w.sum()
    cd = (w[:, None] * dst).sum(0) / w.sum()
    H = ((src - cs) * w[:, None]).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    D = np.eye(3)
    if fix_reflection:
        D[2, 2] = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ D @ U.T
    return R, cd - R @ cs


def sse(R, t, src, dst, w=None):
    w = np.ones(len(src)) if w is None else w
    r = dst - (src @ R.T + t)
    return float((w * (r * r).sum(1)).sum())


def test_recovers_random_transforms_exactly():
    rng = np.random.default_rng(0)
    for k in range(50):
        R = Rotation.random(random_state=k).as_matrix()
        t = rng.normal(scale=0.1, size=3)
        src = rng.normal(scale=0.05, size=(rng.integers(3, 12), 3))
        fit = fit_rigid(src, src @ R.T + t)
        assert np.abs(fit.R - R).max() < 1e-9
        assert np.abs(fit.t - t).max() < 1e-9
        assert fit.rms < 1e-9
        assert fit.n_used == len(src)


def test_agrees_with_kabsch_on_noisy_data():
    rng = np.random.default_rng(1)
    for k in range(30):
        R = Rotation.random(random_state=100 + k).as_matrix()
        src = rng.normal(scale=0.05, size=(8, 3))
        dst = src @ R.T + rng.normal(size=3) + rng.normal(scale=2e-3, size=(8, 3))
        fit = fit_rigid(src, dst)
        Rk, tk = kabsch(src, dst)
        assert np.abs(fit.R - Rk).max() < 1e-9
        assert np.abs(fit.t - tk).max() < 1e-9
        r = dst - (src @ fit.R.T + fit.t)
        assert fit.rms == pytest.approx(np.sqrt((r * r).sum(1).mean()), rel=1e-12)


def test_umeyama_reflection_example_gives_proper_rotation():
    # Umeyama (1991), Sec. III: y is x mirrored about the y axis; plain SVD returns the
    # reflection diag(-1, 1). Embedded in 3-D (z = 0) a proper rotation (180 deg about y) fits exactly.
    x = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    y = np.array([[0.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    fit = fit_rigid(x, y)
    assert np.linalg.det(fit.R) == pytest.approx(1.0, abs=1e-12)
    assert np.allclose(fit.R @ fit.R.T, np.eye(3), atol=1e-12)
    assert fit.rms < 1e-12
    # A genuinely 3-D mirror image (non-coplanar points): no rotation fits exactly; the
    # plain SVD answer is a reflection, ours the best proper rotation (= sign-corrected SVD).
    src = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]])
    dst = src * np.array([-1.0, 1.0, 1.0])
    R_plain, _ = kabsch(src, dst, fix_reflection=False)
    assert np.linalg.det(R_plain) < 0
    fit = fit_rigid(src, dst)
    assert np.linalg.det(fit.R) == pytest.approx(1.0, abs=1e-12)
    Rk, tk = kabsch(src, dst)
    assert sse(fit.R, fit.t, src, dst) == pytest.approx(sse(Rk, tk, src, dst), rel=1e-9)
    assert fit.rms > 0.1


def test_weighted_equals_replicated_points_and_is_a_minimum():
    rng = np.random.default_rng(2)
    src = rng.normal(scale=0.05, size=(6, 3))
    R = Rotation.random(random_state=7).as_matrix()
    dst = src @ R.T + 0.02 + rng.normal(scale=5e-3, size=(6, 3))
    w = np.array([1, 2, 3, 1, 4, 2], float)
    fit = fit_rigid(src, dst, weights=w)
    # brute force 1: integer weights = replicated points, unweighted
    rep = np.repeat(np.arange(6), w.astype(int))
    ref = fit_rigid(src[rep], dst[rep])
    assert np.abs(fit.R - ref.R).max() < 1e-9 and np.abs(fit.t - ref.t).max() < 1e-9
    assert fit.rms == pytest.approx(ref.rms, rel=1e-9)
    # brute force 2: no nearby rotation/translation has a lower weighted error
    e0 = sse(fit.R, fit.t, src, dst, w)
    for k in range(300):
        dR = Rotation.from_rotvec(rng.normal(scale=0.02, size=3)).as_matrix()
        assert sse(dR @ fit.R, fit.t + rng.normal(scale=1e-3, size=3), src, dst, w) >= e0
    # weights change the answer (else the test above would be vacuous)
    assert np.abs(fit_rigid(src, dst).R - fit.R).max() > 1e-6


def test_nan_rows_are_ignored():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(6, 3))
    R = Rotation.random(random_state=3).as_matrix()
    dst = src @ R.T + 1.0
    src2, dst2 = src.copy(), dst.copy()
    src2[1, 0] = np.nan
    dst2[4] = np.nan
    fit = fit_rigid(src2, dst2)
    assert fit.n_used == 4
    assert np.abs(fit.R - R).max() < 1e-9


def test_errors():
    src = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    with pytest.raises(FitError, match="at least 3"):
        fit_rigid(src[:2], src[:2])
    with pytest.raises(FitError, match="at least 3"):
        fit_rigid(src, np.where([[True], [False], [False]], np.nan, src))
    line = np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]])
    with pytest.raises(FitError, match="collinear"):
        fit_rigid(line, line + 1.0)
    with pytest.raises(FitError, match="collinear"):
        fit_rigid(np.zeros((4, 3)), np.zeros((4, 3)))
    with pytest.raises(FitError, match="non-negative"):
        fit_rigid(src, src, weights=[1, -1, 1])


def test_batch_agrees_with_single_and_flags_bad_frames():
    rng = np.random.default_rng(4)
    T, N = 40, 5
    src = rng.normal(scale=0.05, size=(T, N, 3))
    Rs = Rotation.random(T, random_state=5).as_matrix()
    dst = np.einsum("tij,tnj->tni", Rs, src) + rng.normal(size=(T, 1, 3)) + rng.normal(scale=1e-3, size=(T, N, 3))
    src[3, 0] = np.nan
    dst[7, 1:4] = np.nan          # 2 usable: not ok
    src[11] = np.linspace(0, 1, N)[:, None] * np.array([1.0, 2.0, 3.0])  # collinear: not ok
    out = fit_rigid_batch(src, dst)
    assert out.R.shape == (T, 3, 3) and out.t.shape == (T, 3) and out.rms.shape == (T,)
    assert not out.ok[7] and not out.ok[11]
    assert np.isnan(out.R[7]).all() and np.isnan(out.rms[11])
    assert out.ok.sum() == T - 2
    for k in np.flatnonzero(out.ok):
        f = fit_rigid(src[k], dst[k])
        assert np.abs(out.R[k] - f.R).max() < 1e-12
        assert np.abs(out.t[k] - f.t).max() < 1e-12
        assert out.rms[k] == pytest.approx(f.rms, rel=1e-9, abs=1e-15)
        assert out.n_used[k] == f.n_used
    assert np.allclose(np.linalg.det(out.R[out.ok]), 1.0)


def test_batch_shared_source_and_large_stack():
    rng = np.random.default_rng(5)
    T = 250_000
    src = np.array([[0.0, 0.045, 0], [-0.039, -0.0225, 0], [0.039, -0.0225, 0]])
    Rs = Rotation.from_rotvec(rng.normal(scale=0.3, size=(T, 3))).as_matrix()
    t = rng.normal(scale=0.01, size=(T, 3)) + [0, 0, 0.06]
    dst = np.einsum("tij,nj->tni", Rs, src) + t[:, None, :]
    out = fit_rigid_batch(src, dst)
    assert out.ok.all()
    assert np.abs(out.R - Rs).max() < 1e-9
    assert np.abs(out.t - t).max() < 1e-9
    empty = fit_rigid_batch(np.zeros((0, 3, 3)), np.zeros((0, 3, 3)))
    assert empty.R.shape == (0, 3, 3) and empty.ok.shape == (0,)


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=60, derandomize=True, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(3, 9), st.floats(1e-3, 10.0))
def test_property_proper_rotation_and_optimality(seed, n, scale):
    rng = np.random.default_rng(seed)
    src = rng.normal(scale=scale, size=(n, 3))
    dst = rng.normal(scale=scale, size=(n, 3))           # unrelated point sets: still a best rotation
    fit = fit_rigid(src, dst)
    assert np.linalg.det(fit.R) == pytest.approx(1.0, abs=1e-9)
    assert np.allclose(fit.R @ fit.R.T, np.eye(3), atol=1e-9)
    Rk, tk = kabsch(src, dst)
    assert sse(fit.R, fit.t, src, dst) <= sse(Rk, tk, src, dst) * (1 + 1e-9) + 1e-12 * scale**2
