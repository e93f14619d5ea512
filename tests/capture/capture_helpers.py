"""Helpers for the capture tests: small synthetic captures with fixed seeds."""

from __future__ import annotations

import numpy as np

from softsense.capture.types import SENSOR_DEVICE, ACTUATION_DEVICE, Analogs, Capture, Markers


def make_capture(seed: int = 0, n_frames: int = 30, n_markers: int = 4, k: int = 10, rate: float = 100.0,
                 first_frame: int = 1, gaps: int = 5) -> Capture:
    """Markers (mm-scale values in metres) with ``gaps`` missing samples, 12 LDR + 2 pressure channels."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-0.5, 0.5, size=(n_frames, n_markers, 3))
    for _ in range(gaps):
        pos[rng.integers(n_frames), rng.integers(n_markers)] = np.nan
    names = tuple(f"joint:M{i + 1}" for i in range(n_markers))
    mk = Markers(pos, names, rate, first_frame)
    ta = n_frames * k
    ldr = rng.integers(0, 1024, size=(ta, 12)).astype(float)
    pr = rng.uniform(0, 50e3, size=(ta, 2))
    an = Analogs(np.concatenate([ldr, pr], axis=1),
                 tuple(f"LDR{i:02d}" for i in range(1, 13)) + ("P1", "P2"),
                 (SENSOR_DEVICE,) * 12 + (ACTUATION_DEVICE,) * 2,
                 ("counts",) * 12 + ("Pa",) * 2, rate * k, mk.t0)
    return Capture(markers=mk, analogs=an, metadata={"robot": "joint", "seed": seed, "sequence": "train"})
