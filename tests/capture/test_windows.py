"""Sensor windows: vectorised vs a slow loop, and a hand case with aligned times."""

from __future__ import annotations


import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from softsense.capture.windows import sensor_windows


def _slow(samples, t0, rate, times, w, tol=1e-6):
    """Reference: scan sample times one by one (sample j at t0 + j / rate)."""
    n, c = len(times), samples.shape[1]
    ts = len(samples)
    x = np.full((n, w, c), np.nan, np.float32)
    valid = np.zeros(n, bool)
    for i, t in enumerate(times):
        at_or_before = [j for j in range(ts + 1) if t0 + j / rate <= t + tol / rate]
        if not at_or_before:
            continue
        k = max(at_or_before)  # j = ts means the frame is after the stream's last sample
        if w - 1 <= k <= ts - 1:
            x[i] = samples[k - w + 1:k + 1]
            valid[i] = True
    return x, valid


def test_hand_case_aligned_times():
    # 1000 Hz sensors, 100 Hz frames, both from t=0: frame f at f/100 s ends exactly on sample 10 f
    samples = np.arange(100, dtype=float)[:, None] * [1.0, -1.0]
    times = np.arange(10) / 100.0
    w = sensor_windows(samples, 0.0, 1000.0, times, 10)
    assert w.x.shape == (10, 10, 2) and w.x.dtype == np.float32
    assert w.valid.tolist() == [False] + [True] * 9  # frame 0 has only sample 0 before it
    np.testing.assert_array_equal(w.last_index, np.arange(10) * 10)
    np.testing.assert_array_equal(w.x[1, :, 0], np.arange(1, 11))  # samples 1..10, oldest first
    np.testing.assert_array_equal(w.x[9, -1], [90, -90])
    assert np.isnan(w.x[0]).all()


def test_float_time_tolerance_picks_sample_at_frame_time():
    # sensors from t0 = 1 ms; frame at t0 + 10 ms: (0.011 - 0.001) * 1000 = 9.999999999999998
    t0 = 0.001
    assert (0.011 - t0) * 1000 < 10
    w = sensor_windows(np.arange(40.0)[:, None], t0, 1000.0, np.array([0.011, 0.021]), 10)
    assert w.last_index.tolist() == [10, 20]
    assert w.x[0, -1, 0] == 10 and w.x[0, 0, 0] == 1
    # without tolerance the float error would drop the sample at the frame time
    assert sensor_windows(np.arange(40.0)[:, None], t0, 1000.0, np.array([0.011]), 10, tol=0.0).last_index[0] == 9


def test_frames_after_stream_end_invalid():
    w = sensor_windows(np.ones((50, 3)), 0.0, 1000.0, np.array([0.049, 0.0495, 0.05, 0.2]), 5)
    assert w.valid.tolist() == [True, True, False, False]


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 6), st.integers(1, 40), st.floats(-0.05, 0.05), st.sampled_from([100.0, 250.0, 1000.0]),
       st.integers(0, 10**6))
def test_matches_slow_loop(w, ts, t0, rate, seed):
    rng = np.random.default_rng(seed)
    samples = rng.normal(size=(ts, 3))
    times = np.sort(rng.uniform(t0 - 0.02, t0 + ts / rate + 0.02, size=15))
    fast = sensor_windows(samples, t0, rate, times, w)
    x, valid = _slow(samples, t0, rate, times, w)
    np.testing.assert_array_equal(fast.valid, valid)
    np.testing.assert_array_equal(fast.x[valid], x[valid])
    assert np.isnan(fast.x[~valid]).all()
