"""softsense._numerics against scipy (the routines it replaces on the start-up path)."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.interpolate import PchipInterpolator
from scipy.signal import lfilter

from softsense._numerics import first_order_filter, pchip


@pytest.mark.parametrize("n", [2, 3, 4, 17])
def test_pchip_matches_scipy_with_extrapolation(n):
    rng = np.random.default_rng(n)
    x = np.cumsum(rng.uniform(0.1, 2.0, n))
    y = rng.normal(size=(n, 3, 2))
    y[n // 2] = y[n // 2 - 1]  # a flat piece and a sign change of the slopes
    t = np.linspace(x[0] - 1.0, x[-1] + 1.0, 301)
    t = np.concatenate([t, x])  # knots exactly
    np.testing.assert_allclose(pchip(x, y, t), PchipInterpolator(x, y, axis=0)(t), rtol=1e-12, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3), min_size=2, max_size=12), st.integers(0, 2**31 - 1))
def test_pchip_preserves_monotone_data(vals, seed):
    y = np.sort(np.asarray(vals))
    x = np.cumsum(np.random.default_rng(seed).uniform(0.05, 3.0, len(y)))
    t = np.linspace(x[0], x[-1], 500)
    out = pchip(x, y, t)
    assert np.all(np.diff(out) >= -1e-9 * (1.0 + np.abs(y).max()))
    assert out.min() >= y.min() - 1e-9 * (1 + abs(y.min())) and out.max() <= y.max() + 1e-9 * (1 + abs(y.max()))


def test_pchip_refuses_bad_knots():
    with pytest.raises(ValueError):
        pchip(np.array([0.0, 0.0, 1.0]), np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError):
        pchip(np.array([0.0]), np.zeros(1), np.zeros(2))


@pytest.mark.parametrize("no_numba", [False, True])
def test_first_order_filter_matches_lfilter(monkeypatch, no_numba):
    if no_numba:
        monkeypatch.setenv("SOFTSENSE_NO_NUMBA", "1")
    rng = np.random.default_rng(3)
    x = rng.normal(size=(500, 4, 3))
    a = 1.0 - np.exp(-1e-3 / 0.02)
    # the actuation lag: b = [0, a], a = [1, -(1 - a)], zero state
    y, _ = first_order_filter(0.0, a, 1.0 - a, x)
    np.testing.assert_allclose(y, lfilter([0.0, a], [1.0, -(1.0 - a)], x, axis=0), rtol=0, atol=1e-13)
    # the light memory: b = [1 - c], a = [1, -c], with an initial state
    c = 0.97
    zi = rng.normal(size=(4, 3))
    y2, zf = first_order_filter(1.0 - c, 0.0, c, x, zi=zi[None])
    ref, zref = lfilter([1.0 - c], [1.0, -c], x, axis=0, zi=zi[None])
    np.testing.assert_allclose(y2, ref, rtol=0, atol=1e-13)
    np.testing.assert_allclose(zf, zref, rtol=0, atol=1e-13)


def test_first_order_filter_step_response_closed_form():
    """A unit step through y[n] = c y[n-1] + (1 - c) x[n-1]: y[n] = 1 - c^n."""
    c = 0.9
    y, _ = first_order_filter(0.0, 1.0 - c, c, np.ones((50, 1)))
    np.testing.assert_allclose(y[:, 0], 1.0 - c ** np.arange(50), rtol=0, atol=1e-14)
