"""Actuation sequences: chamber pressures, payload schedules and pushes, deterministic from a seed.

Generic over the number of chambers (the joint has 3 bellows, the membrane 4 chambers).

An episode is split into segments (durations drawn from ``segment_s``). In each segment the
payload is constant (drawn from the sequence's payload list) and each chamber independently
follows one commanded-pressure pattern drawn from the sequence's families:

``sequence="train"`` (as the paper's training captures: span the workspace)
    * ``smooth``: monotone cubic (PCHIP) through random knots, uniform in [p_min, p_max],
      knot spacing uniform in ``train_knot_spacing_s``;
    * ``steps``: random levels, uniform in [p_min, p_max], held for ``train_step_hold_s``.
    Payloads from ``train_payload_g`` (default 0, 100, ..., 500 g).

``sequence="test"`` (a different family, as the paper's test captures)
    * ``sine``: offset + amplitude sinusoid, frequency uniform in ``test_sine_frequency_hz``,
      amplitude 20-50 % of the range, random phase, fully inside [p_min, p_max];
    * ``ramps``: piecewise linear between random levels, segment durations in ``test_ramp_s``.
    Payloads from ``test_payload_g`` (default 50, 150, ..., 450 g: loads never seen in training).

The commanded pressure goes through a first-order valve/tube lag (time constant ``time_constant``,
exact discretisation for a command held over each sample interval), starting vented at p_min.
Optional pushes: a Poisson process (``push_rate_hz``) of constant horizontal forces of random
direction and magnitude up to ``push_force_max`` applied at ``push_point`` (top-frame coordinates).
Train and test streams with the same seed are independent (the sequence name enters the seed).
"""

from __future__ import annotations

from dataclasses import dataclass
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from softsense._numerics import first_order_filter, pchip
from softsense.errors import ConfigError

__all__ = ["ActuationConfig", "Actuation", "actuation_config", "PressureSensorConfig", "pressure_sensor_config",
           "pressure_readings", "actuation_sequence", "first_order_lag",
           "SEQUENCES", "FAMILIES"]

SEQUENCES = ("train", "test")
FAMILIES = {"train": ("smooth", "steps"), "test": ("sine", "ramps")}


def _range(name: str, v: Any, positive: bool = True) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in v)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"actuation {name} must be [min, max], got {v!r}") from exc
    if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi and (lo > 0 if positive else lo >= 0)):
        raise ConfigError(f"actuation {name} must be finite, ordered and {'> 0' if positive else '>= 0'}: {v!r}")
    return lo, hi


@dataclass(frozen=True)
class ActuationConfig:
    """Actuation settings (SI units). Build from a robot config with :func:`actuation_config`.

    Attributes
    ----------
    pressure_min, pressure_max : Pa, commanded pressure range (p_max < burst_pressure)
    burst_pressure : Pa, the configured burst limit
    time_constant : s, first-order valve/tube lag (0 = none)
    segment_s : (min, max) s, duration of a constant-payload segment
    train_payload_kg, test_payload_kg : payload values (kg) for each sequence
    train_knot_spacing_s, train_step_hold_s : (min, max) s, train family parameters
    test_sine_frequency_hz : (min, max) Hz; test_ramp_s : (min, max) s, test family parameters
    push_rate_hz : pushes per second (0 = none); push_force_max : N; push_duration_s : (min, max) s
    push_point : (3,) m, top-frame coordinates where pushes act
    """

    pressure_min: float = 0.0
    pressure_max: float = 60e3
    burst_pressure: float = 100e3
    time_constant: float = 0.06
    segment_s: tuple[float, float] = (4.0, 12.0)
    train_payload_kg: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
    test_payload_kg: tuple[float, ...] = (0.05, 0.15, 0.25, 0.35, 0.45)
    train_knot_spacing_s: tuple[float, float] = (0.4, 1.5)
    train_step_hold_s: tuple[float, float] = (0.3, 2.0)
    test_sine_frequency_hz: tuple[float, float] = (0.05, 0.8)
    test_ramp_s: tuple[float, float] = (0.5, 4.0)
    push_rate_hz: float = 0.0
    push_force_max: float = 3.0
    push_duration_s: tuple[float, float] = (0.2, 1.0)
    push_point: tuple[float, float, float] = (0.0, 0.0, 0.03)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.pressure_min) and np.isfinite(self.pressure_max) and np.isfinite(self.burst_pressure)):
            raise ConfigError("actuation pressures must be finite")
        if not self.pressure_min < self.pressure_max:
            raise ConfigError(f"pressure_min {self.pressure_min} Pa must be below pressure_max {self.pressure_max} Pa")
        if not self.pressure_max < self.burst_pressure:
            raise ConfigError(f"pressure_max {self.pressure_max / 1e3:.1f} kPa must be below the burst limit "
                              f"{self.burst_pressure / 1e3:.1f} kPa")
        if self.pressure_min < -101325.0:
            raise ConfigError("pressure_min below -1 atm")
        if not (np.isfinite(self.time_constant) and self.time_constant >= 0):
            raise ConfigError(f"time_constant must be >= 0, got {self.time_constant}")
        for name in ("segment_s", "train_knot_spacing_s", "train_step_hold_s", "test_sine_frequency_hz",
                     "test_ramp_s", "push_duration_s"):
            object.__setattr__(self, name, _range(name, getattr(self, name)))
        for name in ("train_payload_kg", "test_payload_kg"):
            vals = tuple(float(x) for x in getattr(self, name))
            if not vals or any(not (np.isfinite(x) and x >= 0) for x in vals):
                raise ConfigError(f"{name} must be a non-empty list of masses >= 0, got {vals!r}")
            object.__setattr__(self, name, vals)
        if not (np.isfinite(self.push_rate_hz) and self.push_rate_hz >= 0):
            raise ConfigError("push_rate_hz must be >= 0")
        if not (np.isfinite(self.push_force_max) and self.push_force_max >= 0):
            raise ConfigError("push_force_max must be >= 0")
        pp = tuple(float(x) for x in self.push_point)
        if len(pp) != 3 or not all(np.isfinite(pp)):
            raise ConfigError("push_point must be 3 finite numbers")
        object.__setattr__(self, "push_point", pp)


class Actuation(NamedTuple):
    """An actuation sequence sampled at ``rate_hz``.

    times : (T,) float64, s, from 0
    command : (T, n) float64, Pa, commanded chamber pressures (before the valve lag)
    pressures : (T, n) float64, Pa, chamber pressures (after the lag), within [p_min, p_max]
    payload_kg : (T,) float64, kg
    force : (T, 3) float64, N, robot frame, external push (zeros without pushes)
    force_point : (3,) float64, m, top-frame coordinates where ``force`` acts
    segment : (T,) int64, segment index (the payload changes only between segments)
    """

    times: np.ndarray
    command: np.ndarray
    pressures: np.ndarray
    payload_kg: np.ndarray
    force: np.ndarray
    force_point: np.ndarray
    segment: np.ndarray


_KEYS = {
    "pressure_min_kPa", "pressure_max_kPa", "burst_pressure_kPa", "valve_time_constant_ms", "segment_s",
    "train_payload_g", "test_payload_g", "train_knot_spacing_s", "train_step_hold_s", "test_sine_frequency_hz",
    "test_ramp_s", "push_rate_hz", "push_force_max_N", "push_duration_s", "push_point_mm",
}


def actuation_config(section: Mapping[str, Any] | None, *, burst_pressure: float, payloads: bool = True,
                     where: str = "[actuation]") -> ActuationConfig:
    """Actuation settings from a robot config's ``[actuation]`` table (kPa, ms, g, mm -> SI).

    section : the ``[actuation]`` table of the merged robot config (file units); missing keys take
    the :class:`ActuationConfig` defaults. burst_pressure : Pa, the mechanics' burst limit (from the
    robot's validated mechanics model, so one ``--set`` reaches both); an ``[actuation]
    burst_pressure_kPa`` may only lower it. payloads : whether the robot carries payloads (the
    default payload lists); without, the default payload is zero.
    """
    sec = dict(section or {})
    unknown = sorted(set(sec) - _KEYS)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(_KEYS)}")
    d = ActuationConfig()
    try:
        burst = float(burst_pressure)
        if "burst_pressure_kPa" in sec:
            burst = min(burst, float(sec["burst_pressure_kPa"]) * 1e3)
        kw: dict[str, Any] = dict(
            pressure_min=float(sec.get("pressure_min_kPa", d.pressure_min / 1e3)) * 1e3,
            pressure_max=float(sec.get("pressure_max_kPa", d.pressure_max / 1e3)) * 1e3,
            burst_pressure=burst,
            time_constant=float(sec.get("valve_time_constant_ms", d.time_constant * 1e3)) * 1e-3,
            segment_s=sec.get("segment_s", d.segment_s),
            train_payload_kg=tuple(float(g) / 1000.0 for g in sec["train_payload_g"]) if "train_payload_g" in sec
            else (d.train_payload_kg if payloads else (0.0,)),
            test_payload_kg=tuple(float(g) / 1000.0 for g in sec["test_payload_g"]) if "test_payload_g" in sec
            else (d.test_payload_kg if payloads else (0.0,)),
            train_knot_spacing_s=sec.get("train_knot_spacing_s", d.train_knot_spacing_s),
            train_step_hold_s=sec.get("train_step_hold_s", d.train_step_hold_s),
            test_sine_frequency_hz=sec.get("test_sine_frequency_hz", d.test_sine_frequency_hz),
            test_ramp_s=sec.get("test_ramp_s", d.test_ramp_s),
            push_rate_hz=float(sec.get("push_rate_hz", d.push_rate_hz)),
            push_force_max=float(sec.get("push_force_max_N", d.push_force_max)),
            push_duration_s=sec.get("push_duration_s", d.push_duration_s),
            push_point=tuple(float(x) * 1e-3 for x in sec["push_point_mm"]) if "push_point_mm" in sec
            else d.push_point,
        )
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from exc
    try:
        return ActuationConfig(**kw)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def first_order_lag(command: np.ndarray, rate_hz: float, time_constant: float, initial: float | np.ndarray) -> np.ndarray:
    """First-order lag of a command held constant over each sample interval (exact discretisation).

    ``y[0] = initial``, ``y[k] = y[k-1] + (1 - exp(-dt / tau)) (u[k-1] - y[k-1])``.
    command : (T, n) float64 (any unit); rate_hz : Hz; time_constant : s (0 = pass-through)
    -> (T, n) float64
    """
    u = np.asarray(command, dtype=np.float64)
    if time_constant <= 0:
        return u.copy()
    a = 1.0 - np.exp(-1.0 / (rate_hz * time_constant))
    y0 = np.broadcast_to(np.asarray(initial, dtype=np.float64), u.shape[1:])
    dev, _ = first_order_filter(0.0, a, 1.0 - a, u - y0)
    return dev + y0


def _uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def _pattern(rng: np.random.Generator, family: str, t: np.ndarray, cfg: ActuationConfig) -> np.ndarray:
    """Commanded pressure of one chamber over one segment; t (K,) s from the segment start."""
    lo, hi = cfg.pressure_min, cfg.pressure_max
    dur = float(t[-1]) if len(t) > 1 else 0.0
    if family == "smooth":
        knots = [0.0]
        while knots[-1] < dur:
            knots.append(knots[-1] + _uniform(rng, cfg.train_knot_spacing_s))
        vals = rng.uniform(lo, hi, len(knots))
        if len(knots) < 2:
            return np.full(len(t), vals[0])
        return pchip(np.array(knots), vals, t)
    if family == "steps":
        out = np.empty(len(t))
        start = 0.0
        while True:
            hold = _uniform(rng, cfg.train_step_hold_s)
            sel = (t >= start) & (t < start + hold)
            out[sel] = rng.uniform(lo, hi)
            start += hold
            if start > dur:
                break
        return out
    if family == "sine":
        f = _uniform(rng, cfg.test_sine_frequency_hz)
        amp = rng.uniform(0.2, 0.5) * (hi - lo)
        off = rng.uniform(lo + amp, hi - amp)
        return off + amp * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    if family == "ramps":
        knots = [0.0]
        while knots[-1] < dur:
            knots.append(knots[-1] + _uniform(rng, cfg.test_ramp_s))
        vals = rng.uniform(lo, hi, len(knots))
        return np.interp(t, knots, vals)
    raise ConfigError(f"unknown actuation family {family!r}")  # pragma: no cover


def actuation_sequence(config: ActuationConfig, n_chambers: int, duration_s: float, rate_hz: float, seed: int,
                       sequence: str = "train") -> Actuation:
    """A seeded actuation sequence (see the module docstring for the families).

    n_chambers : number of chambers (joint 3, membrane 4); duration_s : s; rate_hz : Hz (sample
    rate of all outputs); seed : int; sequence : ``"train"`` or ``"test"``.
    Raises :class:`ConfigError` for an unknown sequence or non-positive sizes.
    """
    if sequence not in SEQUENCES:
        raise ConfigError(f"unknown sequence {sequence!r}; expected one of {SEQUENCES}")
    if int(n_chambers) != n_chambers or n_chambers < 1:
        raise ConfigError(f"n_chambers must be a positive integer, got {n_chambers!r}")
    if not (np.isfinite(duration_s) and duration_s > 0 and np.isfinite(rate_hz) and rate_hz > 0):
        raise ConfigError("duration_s and rate_hz must be positive")
    n = int(n_chambers)
    T = max(int(round(duration_s * rate_hz)), 1)
    times = np.arange(T) / rate_hz
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), SEQUENCES.index(sequence)]))
    fams = FAMILIES[sequence]
    payloads = config.train_payload_kg if sequence == "train" else config.test_payload_kg

    command = np.empty((T, n))
    payload = np.empty(T)
    segment = np.empty(T, dtype=np.int64)
    start, k = 0, 0
    while start < T:
        length = max(int(round(_uniform(rng, config.segment_s) * rate_hz)), 1)
        stop = min(start + length, T)
        ts = times[start:stop] - times[start]
        for c in range(n):
            command[start:stop, c] = _pattern(rng, fams[int(rng.integers(len(fams)))], ts, config)
        payload[start:stop] = payloads[int(rng.integers(len(payloads)))]
        segment[start:stop] = k
        start, k = stop, k + 1
    np.clip(command, config.pressure_min, config.pressure_max, out=command)
    pressures = first_order_lag(command, rate_hz, config.time_constant, config.pressure_min)

    force = np.zeros((T, 3))
    if config.push_rate_hz > 0 and config.push_force_max > 0:
        n_push = rng.poisson(config.push_rate_hz * T / rate_hz)
        for _ in range(n_push):
            t0 = rng.uniform(0, T / rate_hz)
            dur = _uniform(rng, config.push_duration_s)
            ang = rng.uniform(0, 2 * np.pi)
            mag = rng.uniform(0, config.push_force_max)
            sel = (times >= t0) & (times < t0 + dur)
            force[sel] += mag * np.array([np.cos(ang), np.sin(ang), 0.0])
    return Actuation(times, command, pressures, payload, force, np.array(config.push_point), segment)


# ----------------------------------------------------------------------------- pressure sensors

_PS_KEYS = {"enabled", "range_kPa", "error_percent_fs", "noise_lsb", "response_time_ms", "adc_bits"}


@dataclass(frozen=True)
class PressureSensorConfig:
    """The chamber pressure sensors as the rig reads them (an integrated piezoresistive sensor
    with a ratiometric analog output, read by the board's 10-bit ADC; defaults: NXP MPX5100,
    docs/electronics.md "Pressure sensors").

    enabled : False writes the true (valve-lagged) pressures
    p_low, p_high : Pa, the sensor's rated range; the output is ``Vs (0.04 + 0.9 (p - p_low) /
        (p_high - p_low))`` (0.2 to 4.7 V at 5 V), clipped to the ADC range
    error_fs : fraction of full span: each sensor's offset and gain errors are drawn uniformly in
        +-error_fs (a property of the sensor unit: drawn from the build seed)
    noise_lsb : rms ADC noise, counts; response_time : s, first-order lag of the sensing element
    adc_bits : ADC resolution
    """

    enabled: bool = True
    p_low: float = 0.0
    p_high: float = 100e3
    error_fs: float = 0.01
    noise_lsb: float = 0.7
    response_time: float = 1e-3
    adc_bits: int = 10

    def __post_init__(self) -> None:
        if not (np.isfinite(self.p_low) and np.isfinite(self.p_high) and self.p_high > self.p_low):
            raise ConfigError("pressure_sensor.range_kPa must be [low, high] with high > low")
        for name in ("error_fs", "noise_lsb", "response_time"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"pressure_sensor {name} must be >= 0, got {v}")
        if int(self.adc_bits) != self.adc_bits or not 4 <= self.adc_bits <= 24:
            raise ConfigError(f"pressure_sensor.adc_bits must be an integer in 4..24, got {self.adc_bits}")


def pressure_sensor_config(section: Mapping[str, Any] | None, *,
                           where: str = "[pressure_sensor]") -> PressureSensorConfig:
    """Pressure-sensor settings from a robot config's ``[pressure_sensor]`` table (kPa, %, ms);
    defaults where absent."""
    sec = dict(section or {})
    unknown = sorted(set(sec) - _PS_KEYS)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(_PS_KEYS)}")
    d = PressureSensorConfig()
    try:
        lo, hi = (float(x) * 1e3 for x in sec.get("range_kPa", (d.p_low / 1e3, d.p_high / 1e3)))
        return PressureSensorConfig(
            enabled=bool(sec.get("enabled", d.enabled)), p_low=lo, p_high=hi,
            error_fs=float(sec.get("error_percent_fs", d.error_fs * 100)) / 100,
            noise_lsb=float(sec.get("noise_lsb", d.noise_lsb)),
            response_time=float(sec.get("response_time_ms", d.response_time * 1e3)) * 1e-3,
            adc_bits=int(sec.get("adc_bits", d.adc_bits)))
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def pressure_readings(pressures: np.ndarray, config: PressureSensorConfig, rate_hz: float, *,
                      seed: int | None, unit_seed: int) -> np.ndarray:
    """What the rig's pressure channels record.

    pressures : (T, n) float64, Pa, true chamber pressures at ``rate_hz``; seed : the episode's
    noise stream (None = no noise); unit_seed : draws each sensor's offset and gain error (the
    same sensors in every episode of one build). Returns (T, n) float64, Pa: the lagged,
    mis-calibrated, quantised and noisy reading decoded with the nominal transfer function
    (what firmware without a per-sensor calibration reports).
    """
    p = np.asarray(pressures, dtype=np.float64)
    if not config.enabled:
        return p.copy()
    n = p.shape[1]
    unit = np.random.default_rng(unit_seed)
    offset = unit.uniform(-config.error_fs, config.error_fs, n)
    gain = 1.0 + unit.uniform(-config.error_fs, config.error_fs, n)
    lagged = first_order_lag(p, rate_hz, config.response_time, p[0] if len(p) else 0.0)
    span = config.p_high - config.p_low
    frac = 0.04 + 0.9 * ((lagged - config.p_low) / span * gain + offset)
    full = 2 ** int(config.adc_bits)
    x = frac * full
    if seed is not None and config.noise_lsb > 0:
        x = x + np.random.default_rng(seed).normal(0.0, config.noise_lsb, x.shape)
    counts = np.clip(np.floor(x), 0, full - 1)
    return config.p_low + ((counts + 0.5) / full - 0.04) / 0.9 * span
