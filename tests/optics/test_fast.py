"""The vectorised whole-robot path vs the per-chamber reference path; the lookup table."""

from __future__ import annotations

import numpy as np
import pytest

from softsense.optics import (IrradianceTable, build_fast_optics, build_optics_model, fast_frame_irradiance,
                              frame_irradiance, load_layout)
from softsense.optics.testgeom import joint_scene, membrane_scene

pytest.importorskip("open3d")

TUBE = dict(n_around=20, n_along=10)


def test_fast_matches_reference_path_joint():
    lay = load_layout("joint")
    rest = joint_scene(0.05, 0.0, **TUBE)
    kw = dict(n_patches=64, element_angle=0.2, max_level=2)
    fo = build_fast_optics(lay, rest.meshes, {"top": rest.top_pose}, **kw)
    ref = build_optics_model(lay, rest.meshes, **kw)
    # at the rest frame both refine the same faces: identical sums up to rounding
    a = fast_frame_irradiance(fo, rest.meshes, {"top": rest.top_pose})
    b = frame_irradiance(ref, rest.meshes, {"top": rest.top_pose}, engine="open3d")
    assert b.total.shape == a.total.shape == (12,)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-12)
    # bent: fast keeps the rest-frame refinement, the reference re-adapts -> close, not equal
    js = joint_scene(0.05, 0.5, 1.0, **TUBE)
    a = fast_frame_irradiance(fo, js.meshes, {"top": js.top_pose})
    b = frame_irradiance(ref, js.meshes, {"top": js.top_pose})
    np.testing.assert_allclose(a.direct, b.direct, rtol=1e-9)
    np.testing.assert_allclose(a.total, b.total, rtol=0.03)


def test_fast_matches_reference_path_membrane():
    lay = load_layout("membrane")
    rest = membrane_scene((0, 0, 0, 0), n=8)
    fo = build_fast_optics(lay, rest, {}, n_patches=64, element_angle=0.3)
    ref = build_optics_model(lay, rest, n_patches=64)  # finer reference refinement (0.1 rad)
    infl = membrane_scene((0.004, 0.008, 0.012, 0.016), n=8)
    a = fast_frame_irradiance(fo, infl, {})
    b = frame_irradiance(ref, infl, {})
    np.testing.assert_allclose(a.total, b.total, rtol=0.05)
    assert np.all(a.direct == 0)


def test_irradiance_table_error_against_ray_casting():
    """Per-module table over the module's one reduced coordinate (sheet bulge): the light of a
    module depends on its own chamber only. Linear interpolation of log E on 9 nodes over
    0-20 mm; measured max error against direct ray casting at 7 off-node bulges."""
    lay = load_layout("membrane")
    rest = membrane_scene((0, 0, 0, 0), n=8)
    fo = build_fast_optics(lay, rest, {}, n_patches=64, element_angle=0.3)

    def sampler(c):  # module 1's three LDRs as a function of its bulge (m)
        return fast_frame_irradiance(fo, membrane_scene((float(c[0]), 0, 0, 0), n=8), {}).total[:3]

    table = IrradianceTable.build(sampler, [np.linspace(0.0, 0.02, 9)])
    test = np.array([[0.0013], [0.0041], [0.0068], [0.0097], [0.0123], [0.0151], [0.0189]])
    err = table.max_relative_error(sampler, test)
    assert err < 0.03, err
    np.testing.assert_allclose(table.lookup(np.array([[0.0025]])), [sampler([0.0025])], rtol=1e-9)


def test_joint_table_over_bend():
    lay = load_layout("joint")
    rest = joint_scene(0.05, 0.0, **TUBE)
    fo = build_fast_optics(lay, rest.meshes, {"top": rest.top_pose}, n_patches=48, element_angle=0.5)

    def sampler(c):
        js = joint_scene(0.05, float(c[0]), float(c[1]), **TUBE)
        return fast_frame_irradiance(fo, js.meshes, {"top": js.top_pose}).total

    table = IrradianceTable.build(sampler, [np.linspace(0.0, 0.5, 6), np.linspace(0.0, 2 * np.pi, 13)])
    rng = np.random.default_rng(0)
    test = np.stack([rng.uniform(0.0, 0.5, 6), rng.uniform(0, 2 * np.pi, 6)], axis=1)
    err = table.max_relative_error(sampler, test)
    assert err < 0.08, err


def test_fast_direct_only_matches_reference_direct():
    lay = load_layout("joint")
    js = joint_scene(0.05, 0.4, 2.0, **TUBE)
    fo = build_fast_optics(lay, js.meshes, {"top": js.top_pose}, bounce=False)
    a = fast_frame_irradiance(fo, js.meshes, {"top": js.top_pose})
    b = frame_irradiance(build_optics_model(lay, None, bounce=False), js.meshes, {"top": js.top_pose})
    np.testing.assert_allclose(a.total, b.total, rtol=1e-9)
    np.testing.assert_allclose(a.total, a.direct, rtol=0)
    assert np.all(a.diffuse == 0) and np.all(a.specular == 0)
