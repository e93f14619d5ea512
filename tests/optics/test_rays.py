"""Open3D (Embree, float32) vs numpy (Möller-Trumbore, float64) ray engines."""

from __future__ import annotations

import numpy as np
import pytest

from softsense.errors import ConfigError
from softsense.optics import (LedArray, NumpyEngine, Open3DEngine, ReceiverArray, SurfaceModel, chamber_irradiance,
                              group_faces, make_engine)
from softsense.optics.testgeom import tube

pytest.importorskip("open3d")


def _bellows():
    return tube(0.015, 0.05, 0.8, 1.0, n_around=24, n_along=16, corrugation=0.002, n_folds=5)


def test_closest_hit_parity():
    t = _bellows()
    rng = np.random.default_rng(0)
    o = rng.uniform([-0.006, -0.006, 0.01], [0.006, 0.006, 0.03], (3000, 3))
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hits = []
    for eng in (NumpyEngine(), Open3DEngine()):
        eng.build(t.mesh.vertices, t.mesh.faces)
        hits.append(eng.closest_hit(o, d))
    a, b = hits
    assert np.all(np.isfinite(a.t))  # closed mesh, origins inside: every ray hits
    same = a.face == b.face
    assert same.mean() > 0.995  # edges may go to either neighbour in float32
    np.testing.assert_allclose(a.t, b.t, rtol=1e-4, atol=1e-7)


def test_occlusion_parity_and_tmax_semantics():
    t = _bellows()
    rng = np.random.default_rng(1)
    o = rng.uniform([-0.006, -0.006, 0.005], [0.006, 0.006, 0.03], (3000, 3))
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ref = NumpyEngine()
    ref.build(t.mesh.vertices, t.mesh.faces)
    thit = ref.closest_hit(o, d).t
    tmax = thit * rng.uniform(0.5, 1.5, len(o))
    tmax[np.abs(tmax / thit - 1) < 1e-3] *= 0.9  # keep away from the float32 tie
    occ_np = ref.occluded(o, d, tmax)
    np.testing.assert_array_equal(occ_np, tmax > thit)
    o3 = Open3DEngine()
    o3.build(t.mesh.vertices, t.mesh.faces)
    np.testing.assert_array_equal(o3.occluded(o, d, tmax), occ_np)


def test_irradiance_parity_between_engines():
    t = _bellows()
    T = t.top_pose
    loc = np.array([[0.008 * np.cos(a), 0.008 * np.sin(a), -0.004] for a in np.deg2rad([0, 120, 240])])
    leds = LedArray.make(loc @ T[:3, :3].T + T[:3, 3], np.tile(-T[:3, 2], (3, 1)), 0.5, np.deg2rad(15))
    rxp = np.array([[0.009 * np.cos(a), 0.009 * np.sin(a), 0.001] for a in np.deg2rad([45, 135, 225, 315])])
    rx = ReceiverArray.make(rxp, np.tile([0, 0, 1.0], (4, 1)), face_radius=0.002, face_points=7)
    surf = SurfaceModel.make([0.05, 0.03], f0=[0.03, 0.035], gloss=[20.0, 10.0])
    grp = group_faces(t.mesh.vertices, t.mesh.faces, t.mesh.part, 128)
    a = chamber_irradiance(t.mesh, leds, rx, surf, grouping=grp, engine="numpy")
    b = chamber_irradiance(t.mesh, leds, rx, surf, grouping=grp, engine="open3d")
    assert a.diffuse.min() > 0 and a.direct.min() > 0
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-3, atol=1e-9)


def test_make_engine_rejects_unknown():
    with pytest.raises(ConfigError):
        make_engine("embree9")
    with pytest.raises(ConfigError):
        make_engine(object())
    with pytest.raises(ConfigError):
        NumpyEngine().build(np.zeros((3, 3)), np.array([[0, 1, 5]]))


def test_numba_engine_equals_numpy_engine():
    from softsense.optics.rays_numba import NumbaEngine

    t = _bellows()
    rng = np.random.default_rng(2)
    o = rng.uniform([-0.006, -0.006, 0.005], [0.006, 0.006, 0.03], (2000, 3))
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ref, nb = NumpyEngine(), make_engine("numba")
    assert isinstance(nb, NumbaEngine)
    for e in (ref, nb):
        e.build(t.mesh.vertices, t.mesh.faces)
    a, b = ref.closest_hit(o, d), nb.closest_hit(o, d)
    np.testing.assert_array_equal(a.face, b.face)
    np.testing.assert_allclose(a.t, b.t, rtol=1e-12)
    tmax = a.t * rng.uniform(0.5, 1.5, len(o))
    np.testing.assert_array_equal(nb.occluded(o, d, tmax), ref.occluded(o, d, tmax))
    np.testing.assert_array_equal(nb.occluded(o, d, tmax), tmax > a.t)
    # a ray that misses everything, and an empty scene
    far = np.array([[1.0, 1.0, 1.0]])
    assert not nb.occluded(far, np.array([[0, 0, 1.0]]), np.array([1.0]))[0]
    assert nb.closest_hit(far, np.array([[0, 0, 1.0]])).face[0] == -1
    empty = NumbaEngine()
    empty.build(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    assert not empty.occluded(o[:3], d[:3], np.ones(3)).any()
