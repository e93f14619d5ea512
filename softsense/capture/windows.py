"""Sensor windows per marker frame (the network input of the paper).

For each marker frame at time ``t_f`` the input is the ``W`` most recent sensor samples at or
before ``t_f``: with W = 10 at 1000 Hz and 12 LDR channels that is 12 x 10 = 120 numbers.
Sensor sample ``k`` is at ``sensor_t0 + k / sensor_rate``; the newest sample of frame ``f`` is
``floor((t_f - sensor_t0) * sensor_rate + tol)``, so a sample exactly at the frame time (up to
``tol`` samples of float error) is included.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

__all__ = ["Windows", "sensor_windows"]


class Windows(NamedTuple):
    """Sensor windows of a sequence of frames.

    Attributes
    ----------
    x : (N, W, C) float32, sensor units (raw, not normalised), oldest sample first; NaN rows
        where not ``valid``
    valid : (N,) bool, True where the frame has W samples at or before its time and its
        newest sample exists (a frame after the end of the sensor stream is invalid)
    last_index : (N,) int64, index of the newest sensor sample at or before each frame time
        (may be < W-1 or >= Ts where not valid)
    """

    x: np.ndarray
    valid: np.ndarray
    last_index: np.ndarray


def sensor_windows(samples: np.ndarray, sensor_t0: float, sensor_rate: float, frame_times: np.ndarray,
                   window: int, *, tol: float = 1e-6) -> Windows:
    """The ``window`` most recent sensor samples at or before each frame time.

    Parameters
    ----------
    samples : (Ts, C) array, sensor units, one row per sensor sample
    sensor_t0 : seconds, capture clock, time of ``samples[0]``
    sensor_rate : Hz, sensor sample rate
    frame_times : (N,) float64, seconds, capture clock, marker frame times
    window : W >= 1, samples per window
    tol : tolerance in samples for float time error (a sample within ``tol`` sample periods
        after the frame time still counts as "at" the frame time)

    Returns
    -------
    :class:`Windows` (x (N, W, C) float32, valid (N,) bool, last_index (N,) int64)
    """
    samples = np.asarray(samples)
    if samples.ndim != 2:
        raise ValueError(f"samples must be (Ts, C), got {samples.shape}")
    if window < 1:
        raise ValueError("window must be >= 1")
    if not sensor_rate > 0:
        raise ValueError("sensor_rate must be positive")
    ft = np.asarray(frame_times, dtype=np.float64).reshape(-1)
    ts, c = samples.shape
    pos = (ft - float(sensor_t0)) * float(sensor_rate) + tol
    finite = np.isfinite(pos)
    last = np.full(ft.shape, -1, dtype=np.int64)
    last[finite] = np.floor(np.clip(pos[finite], -2.0**62, 2.0**62)).astype(np.int64)
    valid = finite & (last >= window - 1) & (last <= ts - 1)
    x = np.full((ft.size, window, c), np.nan, dtype=np.float32)
    if valid.any():
        view = sliding_window_view(samples, window, axis=0)  # (Ts-W+1, C, W)
        x[valid] = view[last[valid] - (window - 1)].transpose(0, 2, 1)
    return Windows(x=x, valid=valid, last_index=last)
