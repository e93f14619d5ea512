"""Per-channel input calibration of a new robot build from a short rest recording.

What differs between two builds of the same light sensor: LED intensity (bin, series resistor,
spectral match), LDR sensitivity (R10 of the batch), the distance and angle between them
(placement), the divider resistor. Every one of these *multiplies* the LDR resistance at a
given pose: with ``R = R10 (k E / 10 lx)^-gamma`` a factor ``k`` on the light or ``a`` on R10
gives ``R' = a k^-gamma R``. The ADC reads the low side of the divider,
``c = N Rf / (Rf + R)`` (``N = 2^bits`` counts at the reference voltage), so

    u(c) = ln(N / c - 1) = ln(R / Rf)

is an affine function of ``ln R`` and each of those build differences is a pure per-channel
*offset* in ``u``, the same at every pose. One rest recording (zero pressure, no payload)
per channel therefore fixes it:

    u_cal = u(c_real) - u(rest_real) + u(rest_sim)

maps the real rest level exactly onto the simulated one and, for a multiplicative change,
every other level too. (An affine correction in counts would be exact for none of these: the
divider is a saturating function of R.) What one rest point cannot fix is a change of the
exponent gamma (a gain in ``u`` about the rest level) or ADC gain/offset errors (small, a few
LSB); :meth:`LogRCalibration.fit_guided` fits the per-channel gain and offset in ``u`` from a
guided calibration sequence (the same poses recorded on the real robot and simulated), by
least squares between the two recordings' quantiles.

Counts outside (0.5, N - 0.5) are clipped before the log (a saturated channel carries no
calibration information). The transform is elementwise and monotone; it is applied to raw
count windows before any model (``CalibratedModel``), so a calibrated model directory records
it in model.json (``input_calibration``, :mod:`softsense.modelfile.calibration`, which holds the
transform itself: numpy only, shared with the runtime) rather than folding it into the linear
normalisation. ``softsense calibrate-input`` writes such a directory
(:mod:`softsense.learn.calibrate_commands`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from softsense.errors import ConfigError, LayoutMismatchError
from softsense.modelfile.calibration import (
    DEFAULT_FULL_SCALE,
    InputCalibration,
    calibrate_counts,
    calibration_from_record,
    counts_to_u,
    u_to_counts,
)

__all__ = ["counts_to_u", "u_to_counts", "LogRCalibration", "rest_levels", "CalibratedModel", "DEFAULT_FULL_SCALE"]


def rest_levels(counts: np.ndarray) -> np.ndarray:
    """(T, C) counts of a rest recording -> (C,) float64 rest level per channel (median over
    time, robust to a few spikes). A (C,) input is returned as float64."""
    a = np.asarray(counts, dtype=np.float64)
    if a.ndim == 1:
        return a.copy()
    if a.ndim != 2 or a.shape[0] == 0:
        raise ConfigError(f"a rest recording must be (T, C) counts with T > 0, got {a.shape}")
    return np.median(a, axis=0)


@dataclass(frozen=True)
class LogRCalibration:
    """``u_cal = gain_c (u - pivot_c) + pivot_c + offset_c`` per channel, ``u = ln(N / c - 1)``.

    channels : (C,) names; gain, offset, pivot : (C,) float64 (dimensionless, log-resistance
    units); full_scale : N counts. The rest calibration has gain 1, pivot 0.
    """

    channels: tuple[str, ...]
    gain: tuple[float, ...]
    offset: tuple[float, ...]
    pivot: tuple[float, ...]
    full_scale: float = DEFAULT_FULL_SCALE
    method: str = "rest"

    @staticmethod
    def identity(channels: Sequence[str], full_scale: float = DEFAULT_FULL_SCALE) -> "LogRCalibration":
        n = len(channels)
        return LogRCalibration(tuple(channels), (1.0,) * n, (0.0,) * n, (0.0,) * n, float(full_scale), "identity")

    @staticmethod
    def fit_rest(rest_real: np.ndarray, rest_reference: np.ndarray, channels: Sequence[str], *,
                 full_scale: float = DEFAULT_FULL_SCALE) -> "LogRCalibration":
        """Offsets from a rest recording.

        rest_real : (T, C) or (C,) counts of the real robot at rest (zero pressure, no payload);
        rest_reference : (T', C) or (C,) counts of the simulated robot at rest (the build the
        model was trained for, or the centre of its randomisation).
        """
        r, s = rest_levels(rest_real), rest_levels(rest_reference)
        if r.shape != s.shape or r.shape != (len(channels),):
            raise LayoutMismatchError(f"rest levels of {r.shape} and {s.shape} channels for {len(channels)} names")
        off = counts_to_u(s, full_scale) - counts_to_u(r, full_scale)
        n = len(channels)
        return LogRCalibration(tuple(channels), (1.0,) * n, tuple(float(v) for v in off), (0.0,) * n,
                               float(full_scale), "rest")

    @staticmethod
    def fit_guided(real: np.ndarray, reference: np.ndarray, channels: Sequence[str], *,
                   quantiles: int = 50, full_scale: float = DEFAULT_FULL_SCALE) -> "LogRCalibration":
        """Gain and offset per channel from a guided calibration sequence.

        real, reference : (T, C) and (T', C) counts of the same guided sequence (the same
        poses / pressures) on the real robot and in simulation. Per channel the ``quantiles``
        evenly spaced quantiles of ``u`` are matched by least squares ``u_ref = g u_real + b``
        (quantile matching needs no time alignment between the two recordings).
        """
        a, b = np.asarray(real, np.float64), np.asarray(reference, np.float64)
        if a.ndim != 2 or b.ndim != 2 or a.shape[1] != len(channels) or b.shape[1] != len(channels):
            raise LayoutMismatchError(f"guided recordings must be (T, {len(channels)}), got {a.shape}, {b.shape}")
        q = np.linspace(0.02, 0.98, int(quantiles))
        ua, ub = np.quantile(counts_to_u(a, full_scale), q, axis=0), np.quantile(counts_to_u(b, full_scale), q, axis=0)
        g, o = [], []
        for c in range(len(channels)):
            x, y = ua[:, c], ub[:, c]
            if np.ptp(x) < 1e-9:  # constant channel: offset only
                g.append(1.0)
                o.append(float(np.mean(y - x)))
                continue
            gc, bc = np.polyfit(x, y, 1)
            g.append(float(gc))
            o.append(float(bc))
        n = len(channels)
        return LogRCalibration(tuple(channels), tuple(g), tuple(o), (0.0,) * n, float(full_scale), "guided")

    def transform(self, X: np.ndarray) -> np.ndarray:
        """Calibrate raw counts: X (..., C) counts -> (..., C) float32 calibrated counts (the
        transform of :func:`softsense.modelfile.calibration.calibrate_counts`, the one every
        inference path of a model directory applies)."""
        X = np.asarray(X)
        if X.shape[-1] != len(self.channels):
            raise LayoutMismatchError(f"calibration of {len(self.channels)} channels applied to {X.shape[-1]}")
        g, o, p = (np.asarray(v, np.float64) for v in (self.gain, self.offset, self.pivot))
        return calibrate_counts(X, g, o, p, self.full_scale).astype(np.float32)

    def with_identity(self, channels: Sequence[str]) -> "LogRCalibration":
        """This calibration with ``channels`` reset to gain 1, offset 0, pivot 0 (e.g. channels
        saturated at rest, which carry no calibration information)."""
        drop = set(channels)
        g = tuple(1.0 if c in drop else v for c, v in zip(self.channels, self.gain))
        o = tuple(0.0 if c in drop else v for c, v in zip(self.channels, self.offset))
        p = tuple(0.0 if c in drop else v for c, v in zip(self.channels, self.pivot))
        return LogRCalibration(self.channels, g, o, p, self.full_scale, self.method)

    def to_record(self, *, uncalibrated: Sequence[str] = (), source: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """The checked ``input_calibration`` record of a model directory (model.json)."""
        rec = InputCalibration(self.channels, self.gain, self.offset, self.pivot, self.full_scale, self.method,
                               tuple(uncalibrated), dict(source or {})).to_record()
        calibration_from_record(rec, self.channels)
        return rec

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "channels": list(self.channels), "gain": list(self.gain),
                "offset": list(self.offset), "pivot": list(self.pivot), "full_scale": self.full_scale,
                "domain": "u = ln(N / counts - 1)"}

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> "LogRCalibration":
        try:
            return LogRCalibration(tuple(d["channels"]), tuple(float(v) for v in d["gain"]),
                                   tuple(float(v) for v in d["offset"]), tuple(float(v) for v in d["pivot"]),
                                   float(d.get("full_scale", DEFAULT_FULL_SCALE)), str(d.get("method", "rest")))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"not an input calibration record: {exc}") from None


class CalibratedModel:
    """A fitted estimator behind an input calibration: ``predict(X) = est.predict(cal(X))``.
    X : (N, W, C) raw counts of the new build.

    record : the model directory's ``input_calibration`` record (with its ``source`` and
    ``uncalibrated`` fields) when loaded from one; :meth:`record` rebuilds it otherwise.
    Attributes of the inner estimator (``spec_``, ``net_``, ``input_mean_`` ...) are read
    through; :func:`softsense.learn.finetune.finetune` trains the inner estimator on calibrated
    windows and returns a ``CalibratedModel`` with the same calibration.
    """

    def __init__(self, estimator: Any, calibration: LogRCalibration, record: Mapping[str, Any] | None = None):
        self.estimator = estimator
        self.calibration = calibration
        self._record = dict(record) if record is not None else None

    def __getattr__(self, name: str) -> Any:  # spec_, window_, model_type ... of the inner model
        if name in ("estimator", "calibration", "_record"):
            raise AttributeError(name)
        return getattr(self.estimator, name)

    def record(self) -> dict[str, Any]:
        """The ``input_calibration`` record to store with this model."""
        if self._record is not None:
            return calibration_from_record(self._record, self.calibration.channels).to_record()
        return self.calibration.to_record()

    def predict(self, X: np.ndarray, **kw: Any) -> np.ndarray:
        return self.estimator.predict(self.calibration.transform(X), **kw)
