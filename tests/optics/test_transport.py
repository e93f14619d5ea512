"""Light transport: closed forms, the integrating sphere, Monte Carlo parity, monotonicity."""

from __future__ import annotations

import numpy as np
import pytest

from softsense.errors import ConfigError
from softsense.optics import (ChamberMesh, LedArray, ReceiverArray, SurfaceModel, chamber_irradiance,
                              direct_irradiance, group_faces, lobe_exponent, mc_indirect, split_lens)
from softsense.optics.testgeom import box_chamber, icosphere, signed_volume, tube
from softsense.optics.transport import inside_mask

pytest.importorskip("open3d")


def test_lobe_exponent_values():
    m = lobe_exponent(np.deg2rad([15.0, 30.0, 60.0, 10.0]))
    np.testing.assert_allclose(m, [20.0, 4.82, 1.0, 45.3], rtol=5e-3)
    with pytest.raises(ConfigError):
        lobe_exponent(np.deg2rad(90.0))


def test_flux_closed_form_and_lens_split():
    leds = LedArray.make([[0, 0, 0]], [[0, 0, 1]], 2.0, np.deg2rad(15))
    m = lobe_exponent(np.deg2rad(15))
    assert leds.flux_lm()[0] == pytest.approx(2 * np.pi * 2.0 / (m + 1), rel=1e-12)
    # numeric integral of the lobe over the hemisphere
    th = np.linspace(0, np.pi / 2, 20001)
    integ = np.trapezoid(leds.intensity(np.cos(th)[None])[0] * 2 * np.pi * np.sin(th), th)
    assert integ == pytest.approx(leds.flux_lm()[0], rel=1e-6)
    split, parent = split_lens(leds, 0.0025, 7)
    assert len(split) == 7 and np.all(parent == 0)
    assert split.flux_lm().sum() == pytest.approx(leds.flux_lm()[0], rel=1e-12)
    # half intensity at the half angle
    assert leds.intensity(np.array([[np.cos(np.deg2rad(15))]]))[0, 0] == pytest.approx(1.0, rel=1e-12)


@pytest.mark.parametrize("d", [0.01, 0.02, 0.05])
def test_inverse_square_and_lobe(d):
    half = np.deg2rad(15)
    m = lobe_exponent(half)
    leds = LedArray.make([[0, 0, 0]], [[0, 0, 1]], 0.7, half)
    th = np.deg2rad([0.0, 5.0, 10.0, 20.0])
    # receivers on a sphere of radius d facing the LED: E = I0 cos^m / d^2
    pos = np.stack([d * np.sin(th), np.zeros_like(th), d * np.cos(th)], axis=1)
    rx = ReceiverArray.make(pos, -pos)
    e = direct_irradiance(None, leds, rx)
    np.testing.assert_allclose(e, 0.7 * np.cos(th) ** m / d ** 2, rtol=1e-10)
    # a tilted point receiver adds cos(psi)
    tilt = np.array([[np.sin(0.5), 0, -np.cos(0.5)]])
    e1 = direct_irradiance(None, leds, ReceiverArray.make([[0, 0, d]], tilt))[0]
    assert e1 == pytest.approx(0.7 * np.cos(0.5) / d ** 2, rel=1e-10)
    # a 2 mm-radius face: the 7-point average matches a dense disc integral within 1 %
    rx2 = ReceiverArray.make([[0, 0, d]], tilt, face_radius=0.002, face_points=7)
    e2 = direct_irradiance(None, leds, rx2)[0]
    r = np.sqrt((np.arange(200) + 0.5) / 200) * 0.002
    a = (np.arange(180) + 0.5) / 180 * 2 * np.pi
    R, A = np.meshgrid(r, a)
    u = np.cross(tilt[0], [1.0, 0, 0]); u /= np.linalg.norm(u); v = np.cross(tilt[0], u)
    pts = np.array([0, 0, d]) + (R * np.cos(A)).reshape(-1, 1) * u + (R * np.sin(A)).reshape(-1, 1) * v
    dense = direct_irradiance(None, leds, ReceiverArray.make(pts, np.repeat(tilt, len(pts), 0))).mean()
    assert e2 == pytest.approx(dense, rel=0.01)


def test_occluding_triangle_removes_direct():
    leds = LedArray.make([[0, 0, 0]], [[0, 0, 1]], 1.0, np.deg2rad(15))
    rx = ReceiverArray.make([[0, 0, 0.03], [0.02, 0, 0.03]], [[0, 0, -1], [0, 0, -1]])
    tri = ChamberMesh(np.array([[-0.005, -0.005, 0.015], [0.005, -0.005, 0.015], [0.0, 0.008, 0.015]]),
                      np.array([[0, 1, 2]]), np.array([0]))
    free = direct_irradiance(None, leds, rx)
    for eng in ("numpy", "open3d"):
        blocked = direct_irradiance(tri, leds, rx, engine=eng)
        assert blocked[0] == 0.0 and free[0] > 0
        assert blocked[1] == pytest.approx(free[1], rel=1e-12)  # the other LDR is not shadowed


@pytest.mark.parametrize("engine", ["open3d", "numpy"])
def test_integrating_sphere_identity(engine):
    R, rho = 0.02, 0.05
    sphere = icosphere(R, 4 if engine == "open3d" else 3)
    leds = LedArray.make([[0.003, -0.002, 0.001]], [[0.3, 0.1, 1.0]], 1.0, np.deg2rad(15))
    phi = leds.flux_lm()[0]
    # receivers on the wall, facing the centre, away from the beam
    dirs = np.array([[0, 0, -1.0], [1, 0, 0], [0, -0.6, -0.8], [-0.6, 0.8, 0.0]])
    rx = ReceiverArray.make(dirs * R * 0.99, -dirs)  # just inside the faceted wall
    grp = group_faces(sphere.vertices, sphere.faces, sphere.part, 256)
    e = chamber_irradiance(sphere, leds, rx, SurfaceModel.make([rho]), grouping=grp, engine=engine)
    np.testing.assert_allclose(e.diffuse, rho * phi / (4 * np.pi * R ** 2), rtol=0.02)
    assert np.all(e.direct < 1e-6 * e.diffuse) and np.all(e.specular == 0)


def test_integrating_sphere_lambertian_source_anywhere_inside():
    R, rho = 0.02, 0.04
    sphere = icosphere(R, 4)
    # a Lambertian emitter on the wall lights the whole sphere uniformly: E1 identical at any
    # interior point and orientation
    leds = LedArray.make([[0, 0, -R * 0.995]], [[0, 0, 1]], 1.0, lobe_m=[1.0])
    rx = ReceiverArray.make([[0.005, 0, 0], [0, 0.01, 0.01], [0, 0, 0]], [[1, 0, 0], [0, 0, 1], [0, 1, 0]])
    e = chamber_irradiance(sphere, leds, rx, SurfaceModel.make([rho]))
    np.testing.assert_allclose(e.diffuse, rho * leds.flux_lm()[0] / (4 * np.pi * R ** 2), rtol=0.02)


def _bent_bellows():
    t = tube(0.015, 0.05, 0.7, 0.4, n_around=32, n_along=20, corrugation=0.0015, n_folds=6)
    T = t.top_pose
    loc = np.array([[0.008 * np.cos(a), 0.008 * np.sin(a), -0.004] for a in np.deg2rad([0, 120, 240])])
    leds = LedArray.make(loc @ T[:3, :3].T + T[:3, 3], np.tile(-T[:3, 2], (3, 1)), 0.5, np.deg2rad(15))
    rxp = np.array([[0.009 * np.cos(a), 0.009 * np.sin(a), 0.001] for a in np.deg2rad([45, 135, 225, 315])])
    rx = ReceiverArray.make(rxp, np.tile([0, 0, 1.0], (4, 1)), face_radius=0.002, face_points=7)
    return t.mesh, leds, rx


def test_geometry_is_closed_and_outward():
    mesh, leds, rx = _bent_bellows()
    assert signed_volume(mesh) > 0
    assert inside_mask(mesh, np.concatenate([leds.positions, rx.positions])).all()
    assert not inside_mask(mesh, np.array([[0.0, 0.0, -0.01], [0.1, 0.0, 0.02]])).any()


def test_gather_matches_monte_carlo_reference():
    """Deterministic first-bounce gather (per-face visibility) vs the Monte Carlo path tracer,
    diffuse + glossy specular, in a bent corrugated bellows: within 4 standard errors + 1 %."""
    mesh, leds, rx = _bent_bellows()
    surf = SurfaceModel.make([0.05, 0.03], f0=[0.03, 0.035], gloss=[20.0, 10.0])
    e = chamber_irradiance(mesh, leds, rx, surf, grouping=None)
    mc = mc_indirect(mesh, leds, rx, surf, 30000, rng=np.random.default_rng(1))
    gather = e.diffuse + e.specular
    assert np.all(np.abs(gather - mc.indirect) <= 4 * mc.stderr + 0.01 * mc.indirect), (gather, mc)
    # diffuse-only comparison too (tighter noise)
    surf_d = SurfaceModel.make([0.05, 0.03])
    e_d = chamber_irradiance(mesh, leds, rx, surf_d, grouping=None)
    mc_d = mc_indirect(mesh, leds, rx, surf_d, 30000, rng=np.random.default_rng(2))
    assert np.all(np.abs(e_d.diffuse - mc_d.indirect) <= 4 * mc_d.stderr + 0.01 * mc_d.indirect)
    assert np.all(e_d.specular == 0)


def test_patch_visibility_close_to_face_visibility_on_smooth_tube():
    t = tube(0.015, 0.05, 0.7, 0.4, n_around=32, n_along=20)
    T = t.top_pose
    loc = np.array([[0.008 * np.cos(a), 0.008 * np.sin(a), -0.004] for a in np.deg2rad([0, 120, 240])])
    leds = LedArray.make(loc @ T[:3, :3].T + T[:3, 3], np.tile(-T[:3, 2], (3, 1)), 0.5, np.deg2rad(15))
    rx = ReceiverArray.make([[0.009, 0, 0.001], [-0.009, 0, 0.001]], [[0, 0, 1.0], [0, 0, 1.0]])
    surf = SurfaceModel.make([0.05, 0.03], f0=[0.03, 0.035], gloss=[20.0, 10.0])
    exact = chamber_irradiance(t.mesh, leds, rx, surf)
    grp = group_faces(t.mesh.vertices, t.mesh.faces, t.mesh.part, 192)
    fast = chamber_irradiance(t.mesh, leds, rx, surf, grouping=grp)
    np.testing.assert_allclose(fast.direct, exact.direct, rtol=1e-12)
    np.testing.assert_allclose(fast.diffuse + fast.specular, exact.diffuse + exact.specular, rtol=0.15)


def test_signal_decreases_as_lid_moves_away():
    """A flat diffuse+glossy lid over a (diffused, 2x30 deg) LED and LDRs on the floor. The
    diffuse signal at lateral distance s scales like h^2 / (h^2 + s^2)^2 (narrow beam), which
    falls for h > s / sqrt(3): an LDR 5 mm from the LED sees a monotone fall from h = 6 mm; one
    15 mm away rises first and falls monotonically once h > 15 mm. (With a narrow 2x15 deg beam
    the specular image moves into view as h grows and the near signal rises first too.)"""
    leds = LedArray.make([[0.005, 0.0, 0.003]], [[0, 0, 1]], 1.0, np.deg2rad(30))
    rx = ReceiverArray.make([[0.0, 0.0, 0.001], [0.005, 0.015, 0.001]], [[0, 0, 1], [0, 0, 1]],
                            face_radius=0.002, face_points=7)
    surf = SurfaceModel.make([0.03, 0.03], f0=[0.029, 0.035], gloss=[20.0, 10.0])
    hs = np.linspace(0.006, 0.04, 9)
    totals = []
    for h in hs:
        e = chamber_irradiance(box_chamber(0.07, 0.07, float(h), n=10), leds, rx, surf)
        assert np.all(e.direct == 0)  # LED beside the face, in its plane: no direct light
        totals.append(e.total)
    totals = np.array(totals)
    assert np.all(np.diff(totals[:, 0]) < 0), totals[:, 0]
    far = totals[hs >= 0.015, 1]
    assert np.all(np.diff(far) < 0) and totals[0, 1] < totals[2, 1], totals[:, 1]


def test_bad_inputs_raise_config_error():
    leds = LedArray.make([[0, 0, 0]], [[0, 0, 1]], 1.0, np.deg2rad(15))
    rx = ReceiverArray.make([[0, 0, 0.01]], [[0, 0, -1]])
    box = box_chamber(0.05, 0.05, 0.02, n=4)
    with pytest.raises(ConfigError):
        chamber_irradiance(box, leds, rx, SurfaceModel.make([0.03]))  # part 1 has no surface
    with pytest.raises(ConfigError):
        chamber_irradiance(box, leds, rx, SurfaceModel.make([0.03, 0.03]), engine="nope")
    with pytest.raises(ConfigError):
        SurfaceModel.make([1.5])
    with pytest.raises(ConfigError):
        LedArray.make([[0, 0, 0]], [[0, 0, 0]], 1.0, 0.2)


def test_tube_top_pose_is_a_twist_free_bend():
    for bend_dir in (0.0, 1.0, 2.5):
        t = tube(0.015, 0.05, 0.6, bend_dir, n_around=16, n_along=8)
        R = t.top_pose[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        e_b = np.array([np.cos(bend_dir), np.sin(bend_dir), 0.0])
        np.testing.assert_allclose(R[:, 2], np.cos(0.6) * np.array([0, 0, 1.0]) + np.sin(0.6) * e_b, atol=1e-12)
        np.testing.assert_allclose(R @ np.cross([0, 0, 1.0], e_b), np.cross([0, 0, 1.0], e_b), atol=1e-12)
        # the top cap's centre vertex is the pose's origin; the volume matches pi r^2 l
        assert signed_volume(t.mesh) == pytest.approx(np.pi * 0.015 ** 2 * 0.05, rel=0.03)
        np.testing.assert_allclose(t.mesh.vertices[-1], t.top_pose[:3, 3], atol=1e-15)
