"""The BVH occlusion query (``_ray_kernels.occluded_bvh``) and ``fast_direct_batch`` against the
brute-force numba engine and ``fast_frame_irradiance``: the same answers, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba")

from softsense.optics import _ray_kernels as RK  # noqa: E402
from softsense.optics.fast import build_fast_optics, fast_direct_batch, fast_frame_irradiance  # noqa: E402
from softsense.optics.rays_numba import NumbaEngine, bvh_topology  # noqa: E402
from softsense.sim.bellows import bellows_mesh, bellows_vertices  # noqa: E402

_KW = dict(inner_radius=0.0135, outer_radius=0.019, convolutions=6, rings_per_convolution=8, n_around=24)


def _mesh(tw):
    return bellows_mesh(np.asarray(tw, dtype=np.float64), np.eye(4), **_KW)


def test_bvh_topology_covers_every_face_once():
    m = _mesh([0.2, -0.1, 0.0, 0.0, 0.0, 0.05])
    t = bvh_topology(m.vertices, m.faces, leaf_size=5)
    assert sorted(t.perm.tolist()) == list(range(len(m.faces)))
    leaves = t.left < 0
    assert np.all(t.count[leaves] <= 5) and t.count[leaves].sum() == len(m.faces)
    inner = np.flatnonzero(~leaves)
    assert np.all(t.left[inner] > inner) and np.all(t.start[inner] > inner)  # children after parents


@pytest.mark.parametrize("bend", [0.0, 0.6, 1.2])
def test_bvh_occlusion_equals_brute_force(bend):
    """Rays inside and across a bent bellows (many of them blocked by the folds): the BVH gives
    exactly the brute-force engine's answers, with the topology of another frame."""
    rng = np.random.default_rng(int(bend * 10))
    rest = _mesh([0, 0, 0, 0, 0, 0.05])
    topo = bvh_topology(rest.vertices, rest.faces)
    m = _mesh([bend, 0.3 * bend, 0.05, 0.002, -0.001, 0.045])
    eng = NumbaEngine()
    eng.build(m.vertices, m.faces)
    N = 3000
    a = m.vertices[rng.integers(len(m.vertices), size=N)] * rng.uniform(0.2, 1.0, (N, 1))
    b = m.vertices[rng.integers(len(m.vertices), size=N)] * rng.uniform(0.2, 1.0, (N, 1))
    a[: N // 4] = m.vertices[rng.integers(len(m.vertices), size=N // 4)]  # from the surface itself
    seg = b - a
    L = np.linalg.norm(seg, axis=1)
    ok = L > 1e-6
    a, seg, L = a[ok], seg[ok], L[ok]
    u = seg / L[:, None]
    tm = L * rng.uniform(0.3, 1.0, len(L))
    brute = eng.occluded(a, u, tm)
    F = len(m.faces)
    tri, box = np.empty((F, 9)), np.empty((F, 6))
    RK.triangles(np.ascontiguousarray(m.vertices), np.ascontiguousarray(m.faces, dtype=np.int64), tri, box)
    np.testing.assert_array_equal(tri, eng._tri)
    np.testing.assert_array_equal(box, eng._box)
    nbox = np.empty((len(topo.left), 6))
    RK.refit(tri, box, topo.perm, topo.left, topo.start, topo.count, nbox)
    bvh = RK.occluded_bvh(np.ascontiguousarray(a), np.ascontiguousarray(u), np.ascontiguousarray(tm), tri, box,
                          topo.perm, topo.left, topo.start, topo.count, nbox, 1e-9)
    assert 0.05 < brute.mean() < 0.95  # both outcomes well represented
    np.testing.assert_array_equal(bvh, brute)


def test_fast_direct_batch_equals_per_frame_direct():
    from softsense.robots import load_robot
    from softsense.synth.tables import BellowsScene

    rb = load_robot("joint")
    sc = BellowsScene(rb.mechanics, rb.sensors, 1, bounce=False, engine="numba")
    rng = np.random.default_rng(3)
    tws = np.stack([[*rng.normal(0, 0.5, 2), rng.normal(0, 0.05), *rng.normal(0, 2e-3, 2), rng.uniform(0.03, 0.07)]
                    for _ in range(40)])
    ref = np.stack([sc.irradiance(t).direct for t in tws])
    np.testing.assert_array_equal(sc.direct_batch(tws), ref)
    # a frame by frame check of the inputs fast_direct_batch takes, and its numpy reference
    m = rb.mechanics
    V = bellows_vertices(tws, np.broadcast_to(sc.base, (len(tws), 4, 4)), inner_radius=m.cavity_inner_radius,
                         outer_radius=m.cavity_outer_radius, convolutions=m.convolutions,
                         rings_per_convolution=m.mesh_rings_per_convolution, n_around=m.mesh_n_around)
    Tb = np.stack([[sc.frame(t)[1].get(b, np.eye(4)) for b in sc.fast.bodies] for t in tws])
    for n in range(0, len(tws), 13):
        np.testing.assert_array_equal(V[n], sc.frame(tws[n])[0][0].vertices)
    np.testing.assert_array_equal(fast_direct_batch(sc.fast, V, Tb, backend="numba"), ref)
    num = fast_direct_batch(sc.fast, V[:6], Tb[:6], backend="numpy")
    np.testing.assert_allclose(num, ref[:6], rtol=1e-9, atol=1e-12)
    assert fast_direct_batch(sc.fast, V[:0], Tb[:0]).shape == (0, ref.shape[1])
    e = fast_frame_irradiance(sc.fast, *sc.frame(tws[0]), engine="numba")
    np.testing.assert_array_equal(e.direct, ref[0])
    # some of these frames have blocked direct rays (the occlusion path is exercised), none gains light
    from softsense.synth.tables import _sensor_arrays, unoccluded_direct

    K = ref.shape[1]
    u = np.stack([unoccluded_direct(_sensor_arrays(sc.fast), Tb[n])[0][:K] for n in range(len(tws))])
    assert np.all(ref <= u * (1 + 1e-9)) and np.any(ref < u * (1 - 1e-3))


def test_ldr_low_pass_equals_lfilter(monkeypatch):
    """The LDR light-history low pass (compiled recursion) is scipy's lfilter bit for bit, and
    its numpy fallback is lfilter itself."""
    from scipy.signal import lfilter

    from softsense.optics.ldr import _low_pass

    rng = np.random.default_rng(4)
    x = np.exp(rng.uniform(-6, 8, (5000, 7)))
    x[100:120] = 0.0
    a = float(np.exp(-1e-3 / 1200.0))
    z0 = a * x[0]
    ref = lfilter([1.0 - a], [1.0, -a], x, axis=0, zi=z0[None, :])[0]
    np.testing.assert_array_equal(_low_pass(x, a, z0), ref)
    a2 = float(np.exp(-1e-3 / 0.05))  # a fast filter: the state matters
    np.testing.assert_array_equal(_low_pass(x, a2, 3.0 * np.ones(7)),
                                  lfilter([1.0 - a2], [1.0, -a2], x, axis=0, zi=3.0 * np.ones((1, 7)))[0])
    monkeypatch.setenv("SOFTSENSE_NO_NUMBA", "1")
    np.testing.assert_array_equal(_low_pass(x, a, z0), ref)
