"""The compiled paths of softsense.synth.tables against their references: the exact direct
fallback of many frames at once and the unoccluded direct term, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba")

from softsense.robots import load_robot  # noqa: E402
from softsense.sim.bellows import so3_exp  # noqa: E402
from softsense.synth.tables import OpticsTables, TableResolution  # noqa: E402

TINY = TableResolution(n_length=2, n_bend=3, n_length_coarse=2, n_bend_coarse=2)


@pytest.fixture(scope="module")
def tabs(tmp_path_factory):
    rb = load_robot("joint")
    t = OpticsTables.build(rb.mechanics, rb.sensors, actuation=rb.actuation, resolution=TINY,
                           cache_dir=tmp_path_factory.mktemp("optics-cache"))
    t._logs["model"] = rb.mechanics
    return t


def test_exact_direct_batch_equals_per_frame(tabs):
    rng = np.random.default_rng(8)
    lo, hi = tabs.lo, tabs.hi
    for b in range(3):
        c = rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), (25, 3))
        tw = np.stack([c[:, 1], c[:, 2], rng.normal(0, 0.02, 25), rng.normal(0, 1e-3, 25), rng.normal(0, 1e-3, 25),
                       c[:, 0]], axis=1)
        n0 = tabs.stats["exact_direct"]
        one = np.stack([tabs._exact_direct(b, t) for t in tw])
        many = tabs._exact_direct_batch(b, tw)
        assert tabs.stats["exact_direct"] - n0 == 50
        np.testing.assert_array_equal(many, one)


def test_unoccluded_compiled_equals_numpy(tabs, monkeypatch):
    rng = np.random.default_rng(2)
    T = 700  # more than one chunk of the numpy path
    Tp = np.tile(np.eye(4), (T, 1, 1))
    Tp[:, :3, :3] = so3_exp(rng.normal(0, 0.15, (T, 3)))
    Tp[:, :3, 3] = rng.normal(0, 0.004, (T, 3)) + [0, 0, 0.05]
    fast = tabs._unoccluded_fast_batch(Tp)
    monkeypatch.setenv("SOFTSENSE_NO_NUMBA", "1")
    ref = tabs._unoccluded_fast_batch(Tp)
    assert np.all(ref > 0)
    np.testing.assert_array_equal(fast, ref)
