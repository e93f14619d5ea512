"""LDR (CdS photoresistor) dynamics, voltage divider and ADC.

Static law (per channel c): the light conductance G_l = (E_eff / 10 lx)^gamma / R10 with
E_eff = spectral_factor * E, in parallel with the dark conductance 1 / R_dark, so
R_ss = 1 / (G_l + 1/R_dark). An optional light-memory term (off by default, uncalibrated)
scales G_l by (1 + memory_gain * log10(1 + M / 10 lx)), M a slow low-pass of E (memory_tau).

Dynamics in conductance: dG/dt = (G_ss(E) - G) / tau, tau = tau_rise(E) while G < G_ss (the
LDR brightens) and tau_fall(E) otherwise, tau_rise = tau_rise_10 (E/10 lx)^-rise_exponent,
tau_fall = tau_fall_10 (E/10 lx)^-fall_exponent, both evaluated at the *current* illuminance
(E clamped below at ``e_floor_lux`` so tau stays finite in the dark). Each step holds E
constant and integrates exactly: G <- G_ss + (G - G_ss) exp(-dt / tau).

Divider: LDR on the high side, V = Vcc R_f / (R_f + R); ADC counts = clip(floor(gain * 2^bits
V / Vref + offset + noise), 0, 2^bits - 1), noise ~ N(0, noise_lsb^2).

Irradiance from the light model arrives at the mechanics rate (100 Hz); ``simulate_sensors``
interpolates it linearly in time to the ADC rate (1 kHz) before the LDR dynamics (the LDR
time constants, >= ~3 ms, make the linear ramp indistinguishable from the true light course
at 10 ms spacing for the slow shape changes of the robots; a step becomes a 10 ms ramp).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from softsense.errors import ConfigError

__all__ = ["LdrModel", "LdrState", "SensorTrace", "ldr_steady_conductance", "ldr_taus", "ldr_init",
           "ldr_step", "ldr_resistance", "divider_voltage", "adc_counts", "simulate_sensors",
           "interpolate_irradiance", "auto_fixed_resistor"]


@dataclass(frozen=True, eq=False)
class LdrModel:
    """Static LDR + electronics model of C channels (arrays are (C,) float64 unless noted).

    r10_ohm : resistance at 10 lx (Ohm); gamma : slope of log R vs log E; r_dark_ohm : dark
    resistance (Ohm); spectral_factor : LED-spectrum sensitivity relative to the lux calibration;
    tau_rise_10_s, tau_fall_10_s, rise_exponent, fall_exponent : float, the time-constant law;
    e_floor_lux : float, lower clamp of E in the tau law; memory_gain : float (0 = off);
    memory_tau_s : float; r_fixed_ohm : divider resistor (Ohm); vcc_v, vref_v : float volts;
    adc_bits : int; noise_lsb : float (rms counts); gain : ADC gain; offset_lsb : counts;
    led_drift_per_sqrt_s : float, relative LED brightness random walk per channel (0 = off).
    """

    r10_ohm: np.ndarray
    gamma: np.ndarray
    r_dark_ohm: np.ndarray
    spectral_factor: np.ndarray
    r_fixed_ohm: np.ndarray
    gain: np.ndarray
    offset_lsb: np.ndarray
    tau_rise_10_s: float = 0.020
    tau_fall_10_s: float = 0.030
    rise_exponent: float = 0.40
    fall_exponent: float = 0.20
    e_floor_lux: float = 0.01
    memory_gain: float = 0.0
    memory_tau_s: float = 60.0
    vcc_v: float = 5.0
    vref_v: float = 5.0
    adc_bits: int = 10
    noise_lsb: float = 0.7
    led_drift_per_sqrt_s: float = 0.0

    @staticmethod
    def make(n_channels: int = 12, *, r10_ohm=15e3, gamma=0.65, r_dark_ohm=1e6, spectral_factor=1.0,
             r_fixed_ohm=None, gain=1.0, offset_lsb=0.0, design_lux=(1.0, 2000.0), **kw) -> "LdrModel":
        """Broadcast scalars to ``n_channels``; r_fixed_ohm None = ``auto_fixed_resistor``."""
        b = lambda x: np.broadcast_to(np.asarray(x, dtype=np.float64), (n_channels,)).copy()  # noqa: E731
        r10, g, rd, sf = b(r10_ohm), b(gamma), b(r_dark_ohm), b(spectral_factor)
        if np.any(r10 <= 0) or np.any(g <= 0) or np.any(rd <= 0) or np.any(sf <= 0):
            raise ConfigError("LDR r10, gamma, r_dark and spectral factor must be positive")
        if r_fixed_ohm is None:
            r_fixed_ohm = auto_fixed_resistor(float(np.median(r10)), float(np.median(g)),
                                              float(np.median(rd)), design_lux)
        m = LdrModel(r10, g, rd, sf, b(r_fixed_ohm), b(gain), b(offset_lsb), **kw)
        if np.any(m.r_fixed_ohm <= 0) or m.tau_rise_10_s <= 0 or m.tau_fall_10_s <= 0 or m.memory_tau_s <= 0:
            raise ConfigError("divider resistor and time constants must be positive")
        return m

    @property
    def n_channels(self) -> int:
        return len(self.r10_ohm)

    @property
    def full_scale(self) -> int:
        return 2 ** int(self.adc_bits) - 1

    def with_(self, **changes) -> "LdrModel":
        """A copy with some fields replaced."""
        return replace(self, **changes)


class LdrState(NamedTuple):
    """g_s : (C,) float64 Siemens, LDR conductance; memory_lux : (C,) float64 lux, slow light memory."""

    g_s: np.ndarray
    memory_lux: np.ndarray


class SensorTrace(NamedTuple):
    """Simulated sensor stream.

    counts : (T, C) uint16 ADC counts; times : (T,) float64 s; lux : (T, C) float64 lux at
    the LDR faces (interpolated, drift applied); resistance_ohm : (T, C) float64;
    state : LdrState after the last sample
    """

    counts: np.ndarray
    times: np.ndarray
    lux: np.ndarray
    resistance_ohm: np.ndarray
    state: LdrState


def auto_fixed_resistor(r10_ohm: float, gamma: float, r_dark_ohm: float, design_lux=(1.0, 2000.0)) -> float:
    """R_f = sqrt(R_min R_max) of the LDR's resistance over ``design_lux`` (lux, (lo, hi))."""
    lo, hi = (float(x) for x in design_lux)
    if not 0 < lo < hi:
        raise ConfigError("design_lux must be (lo, hi) with 0 < lo < hi")
    r = lambda e: 1.0 / ((e / 10.0) ** gamma / r10_ohm + 1.0 / r_dark_ohm)  # noqa: E731
    return float(np.sqrt(r(lo) * r(hi)))


def _light_g(model: LdrModel, lux: np.ndarray, memory_lux: np.ndarray | None) -> np.ndarray:
    e = np.clip(np.asarray(lux, dtype=np.float64), 0.0, None) * model.spectral_factor
    g = (e / 10.0) ** model.gamma / model.r10_ohm
    if model.memory_gain and memory_lux is not None:
        g = g * (1.0 + model.memory_gain * np.log10(1.0 + np.clip(memory_lux, 0, None) / 10.0))
    return g


def ldr_steady_conductance(model: LdrModel, lux: np.ndarray, memory_lux: np.ndarray | None = None) -> np.ndarray:
    """(..., C) float64 Siemens: steady-state conductance at illuminance lux (..., C)."""
    return _light_g(model, lux, memory_lux) + 1.0 / model.r_dark_ohm


def ldr_taus(model: LdrModel, lux: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(tau_rise, tau_fall) seconds, arrays shaped like lux (lux, clamped at e_floor_lux)."""
    e = np.maximum(np.asarray(lux, dtype=np.float64), model.e_floor_lux) / 10.0
    return model.tau_rise_10_s * e ** (-model.rise_exponent), model.tau_fall_10_s * e ** (-model.fall_exponent)


def ldr_init(model: LdrModel, lux: np.ndarray) -> LdrState:
    """Steady state at illuminance lux (C,) (memory settled at the same light)."""
    e = np.broadcast_to(np.asarray(lux, dtype=np.float64), (model.n_channels,)).copy()
    return LdrState(ldr_steady_conductance(model, e, e), e)


def ldr_step(model: LdrModel, state: LdrState, lux: np.ndarray, dt: float) -> LdrState:
    """Advance the LDR conductances by dt seconds under constant illuminance lux (C,) (exact)."""
    e = np.asarray(lux, dtype=np.float64)
    mem = state.memory_lux
    if model.memory_gain:
        mem = e + (mem - e) * np.exp(-dt / model.memory_tau_s)
    gss = ldr_steady_conductance(model, e, mem)
    tr, tf = ldr_taus(model, e)
    tau = np.where(state.g_s < gss, tr, tf)
    return LdrState(gss + (state.g_s - gss) * np.exp(-dt / tau), mem)


def ldr_resistance(state: LdrState) -> np.ndarray:
    """(C,) float64 Ohm."""
    return 1.0 / state.g_s


def divider_voltage(model: LdrModel, resistance_ohm: np.ndarray) -> np.ndarray:
    """(..., C) float64 volts at the ADC input (LDR high side, R_f to ground)."""
    return model.vcc_v * model.r_fixed_ohm / (model.r_fixed_ohm + resistance_ohm)


def _counts(model: LdrModel, volts: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
    x = model.gain * (2 ** int(model.adc_bits)) * volts / model.vref_v + model.offset_lsb
    if rng is not None and model.noise_lsb > 0:
        x = x + rng.normal(0.0, model.noise_lsb, size=np.shape(x))
    return np.clip(np.floor(x), 0, model.full_scale).astype(np.int64)


def adc_counts(model: LdrModel, state: LdrState, rng: np.random.Generator | None) -> np.ndarray:
    """(C,) int64 ADC counts of the current state (rng None = noiseless)."""
    return _counts(model, divider_voltage(model, ldr_resistance(state)), rng)


def interpolate_irradiance(lux: np.ndarray, src_rate: float, dst_rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of lux (T, C) sampled at src_rate Hz (t = k / src_rate) onto
    dst_rate Hz. Returns (times (T2,) s, lux (T2, C)) covering [0, (T - 1) / src_rate]."""
    x = np.asarray(lux, dtype=np.float64)
    if x.ndim != 2 or len(x) < 1:
        raise ConfigError(f"irradiance must be (T, C) with T >= 1, got {x.shape}")
    if src_rate <= 0 or dst_rate <= 0:
        raise ConfigError("rates must be positive")
    t_end = (len(x) - 1) / src_rate
    n = int(np.floor(t_end * dst_rate + 1e-9)) + 1
    t = np.arange(n) / dst_rate
    pos = t * src_rate
    i0 = np.minimum(np.floor(pos).astype(np.int64), len(x) - 1)
    i1 = np.minimum(i0 + 1, len(x) - 1)
    w = (pos - i0)[:, None]
    return t, x[i0] * (1 - w) + x[i1] * w


def simulate_sensors(model: LdrModel, irradiance: np.ndarray, mech_rate: float, adc_rate: float = 1000.0,
                     seed: int | None = 0, *, state: LdrState | None = None,
                     led_drift_per_sqrt_s: float | None = None) -> SensorTrace:
    """Sensor stream from light-model illuminance.

    irradiance : (T_mech, C) float64 lux at the LDR faces, sampled at mech_rate Hz;
    adc_rate : Hz; seed : noise/drift seed (None = noiseless, no drift); state : initial
    LdrState (None = steady state at the first sample); led_drift_per_sqrt_s : relative LED
    brightness random walk (per channel, 1/sqrt(s); None = the model's, 0 = off). Returns SensorTrace.
    """
    t, e = interpolate_irradiance(irradiance, mech_rate, adc_rate)
    if e.shape[1] != model.n_channels:
        raise ConfigError(f"irradiance has {e.shape[1]} channels, LDR model {model.n_channels}")
    rng = None if seed is None else np.random.default_rng(seed)
    dt = 1.0 / adc_rate
    drift = model.led_drift_per_sqrt_s if led_drift_per_sqrt_s is None else float(led_drift_per_sqrt_s)
    if drift and rng is not None:
        walk = np.cumsum(rng.normal(0.0, drift * np.sqrt(dt), size=e.shape), axis=0)
        e = e * np.exp(walk)
    st = ldr_init(model, e[0]) if state is None else state
    g = np.empty_like(e)
    if model.memory_gain:
        for k in range(len(e)):
            st = ldr_step(model, st, e[k], dt)
            g[k] = st.g_s
    else:
        gss = ldr_steady_conductance(model, e)
        tr, tf = ldr_taus(model, e)
        ar, af = np.exp(-dt / tr), np.exp(-dt / tf)
        gk = st.g_s.copy()
        for k in range(len(e)):
            d = gk - gss[k]
            gk = gss[k] + d * np.where(d < 0, ar[k], af[k])
            g[k] = gk
        st = LdrState(gk, e[-1].copy())
    r = 1.0 / g
    counts = _counts(model, divider_voltage(model, r), rng).astype(np.uint16)
    return SensorTrace(counts, t, e, r, st)
