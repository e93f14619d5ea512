"""The one capture type that synthetic and real data share.

A :class:`Capture` is what a Vicon trial (or the simulator, which writes the same files)
holds: marker trajectories at the camera rate and analog channels (LDR sensors, chamber
pressures, loads) at a multiple of it, on one clock.

Time alignment
--------------
Both streams are placed on the capture clock (seconds). Marker row ``i`` is at
``markers.t0 + i / markers.rate``; analog row ``k`` is at ``analogs.t0 + k / analogs.rate``.
For a Vicon Nexus export, Frame ``f`` / Sub Frame ``s`` is at ``(f - 1) / frame_rate + s /
analog_rate``: the first analog sample of a frame coincides with that frame's marker sample
(what a Vicon Lock records), so ``t0 = (first_frame - 1) / frame_rate`` for both streams.

Channel roles
-------------
Analog channels belong to devices. softsense writes its own devices with fixed names:
:data:`SENSOR_DEVICE` (the LDR channels), :data:`ACTUATION_DEVICE` (chamber pressures, Pa)
and :data:`LOAD_DEVICE` (payload mass in kg and external forces in N). Foreign captures keep
their device names; select their channels by name.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from softsense.errors import LayoutMismatchError

__all__ = [
    "Markers",
    "Analogs",
    "Capture",
    "SENSOR_DEVICE",
    "ACTUATION_DEVICE",
    "LOAD_DEVICE",
]

SENSOR_DEVICE = "softsense LDR"
ACTUATION_DEVICE = "softsense Pressure"
LOAD_DEVICE = "softsense Load"


def _as_names(names: Iterable[str]) -> tuple[str, ...]:
    return tuple(str(n) for n in names)


@dataclass(frozen=True, eq=False)
class Markers:
    """Marker trajectories.

    Attributes
    ----------
    positions : (T, M, 3) float64, metres, capture (lab) frame; NaN where a marker is missing
    names : M names, ``"Subject:Marker"`` as Vicon writes them (or bare marker names)
    rate : frames per second (Hz)
    first_frame : Vicon frame number of row 0 (Nexus counts from 1)
    """

    positions: np.ndarray
    names: tuple[str, ...]
    rate: float
    first_frame: int = 1

    def __post_init__(self) -> None:
        pos = np.asarray(self.positions, dtype=np.float64)
        if pos.ndim != 3 or pos.shape[2] != 3:
            raise ValueError(f"positions must be (T, M, 3), got {pos.shape}")
        names = _as_names(self.names)
        if len(names) != pos.shape[1]:
            raise ValueError(f"{len(names)} marker names for {pos.shape[1]} markers")
        if len(set(names)) != len(names):
            raise ValueError("marker names must be unique")
        if not self.rate > 0:
            raise ValueError("rate must be positive")
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "rate", float(self.rate))
        object.__setattr__(self, "first_frame", int(self.first_frame))

    @property
    def n_frames(self) -> int:
        return self.positions.shape[0]

    @property
    def t0(self) -> float:
        """Time of row 0 on the capture clock, seconds."""
        return (self.first_frame - 1) / self.rate

    @property
    def times(self) -> np.ndarray:
        """(T,) float64, seconds on the capture clock."""
        return self.t0 + np.arange(self.n_frames) / self.rate

    @property
    def missing(self) -> np.ndarray:
        """(T, M) bool: True where a marker sample is missing (any coordinate NaN)."""
        return np.isnan(self.positions).any(axis=2)

    @property
    def n_gaps(self) -> int:
        """Number of missing marker samples (marker-frames)."""
        return int(self.missing.sum())

    def index(self, name: str) -> int:
        """Column of a marker, by full name or by the part after ``Subject:``."""
        if name in self.names:
            return self.names.index(name)
        short = [i for i, n in enumerate(self.names) if n.split(":", 1)[-1] == name]
        if len(short) == 1:
            return short[0]
        raise KeyError(name)

    def select(self, names: Sequence[str]) -> "Markers":
        """Markers restricted to ``names`` in that order.

        Raises :class:`LayoutMismatchError` naming the missing markers and those present.
        """
        idx, missing = [], []
        for n in names:
            try:
                idx.append(self.index(n))
            except KeyError:
                missing.append(n)
        if missing:
            raise LayoutMismatchError(
                f"markers {missing} not in capture; it has {list(self.names)}")
        return replace(self, positions=self.positions[:, idx, :], names=tuple(self.names[i] for i in idx))


@dataclass(frozen=True, eq=False)
class Analogs:
    """Analog channels sampled at one rate (Nexus "Devices").

    Attributes
    ----------
    samples : (T, C) float64, in ``units`` per channel (volts, ADC counts, Pa, kg, N ...)
    channels : C channel names as written in the file
    devices : C device names, the device each channel belongs to
    units : C unit strings (``"V"``, ``"counts"``, ``"Pa"`` ...)
    rate : samples per second (Hz)
    t0 : time of row 0 on the capture clock, seconds
    """

    samples: np.ndarray
    channels: tuple[str, ...]
    devices: tuple[str, ...]
    units: tuple[str, ...]
    rate: float
    t0: float = 0.0

    def __post_init__(self) -> None:
        s = np.asarray(self.samples, dtype=np.float64)
        if s.ndim != 2:
            raise ValueError(f"samples must be (T, C), got {s.shape}")
        c = s.shape[1]
        for label, seq in (("channels", self.channels), ("devices", self.devices), ("units", self.units)):
            if len(seq) != c:
                raise ValueError(f"{len(seq)} {label} for {c} channels")
        if not self.rate > 0:
            raise ValueError("rate must be positive")
        object.__setattr__(self, "samples", s)
        object.__setattr__(self, "channels", _as_names(self.channels))
        object.__setattr__(self, "devices", _as_names(self.devices))
        object.__setattr__(self, "units", _as_names(self.units))
        object.__setattr__(self, "rate", float(self.rate))
        object.__setattr__(self, "t0", float(self.t0))

    @property
    def n_samples(self) -> int:
        return self.samples.shape[0]

    @property
    def n_channels(self) -> int:
        return self.samples.shape[1]

    @property
    def times(self) -> np.ndarray:
        """(T,) float64, seconds on the capture clock."""
        return self.t0 + np.arange(self.n_samples) / self.rate

    @property
    def labels(self) -> tuple[str, ...]:
        """Unique label per channel: the channel name, or ``"device:channel"`` where names repeat."""
        counts: dict[str, int] = {}
        for ch in self.channels:
            counts[ch] = counts.get(ch, 0) + 1
        return tuple(ch if counts[ch] == 1 else f"{dev}:{ch}" for ch, dev in zip(self.channels, self.devices))

    def index(self, name: str) -> int:
        """Column of a channel, by label, by ``"device:channel"``, or by unique channel name."""
        labels = self.labels
        if name in labels:
            return labels.index(name)
        full = [f"{d}:{c}" for d, c in zip(self.devices, self.channels)]
        if name in full:
            return full.index(name)
        raise KeyError(name)

    def select(self, names: Sequence[str]) -> "Analogs":
        """Channels ``names`` in that order; :class:`LayoutMismatchError` if any is absent."""
        idx, missing = [], []
        for n in names:
            try:
                idx.append(self.index(n))
            except KeyError:
                missing.append(n)
        if missing:
            raise LayoutMismatchError(
                f"channels {missing} not in capture; it has {list(self.labels)}")
        return self._take(idx)

    def device(self, name: str) -> "Analogs | None":
        """The channels of one device, or None if the capture has no such device."""
        idx = [i for i, d in enumerate(self.devices) if d == name]
        return self._take(idx) if idx else None

    def _take(self, idx: list[int]) -> "Analogs":
        return replace(
            self,
            samples=self.samples[:, idx],
            channels=tuple(self.channels[i] for i in idx),
            devices=tuple(self.devices[i] for i in idx),
            units=tuple(self.units[i] for i in idx),
        )

    @staticmethod
    def concat(parts: Sequence["Analogs"]) -> "Analogs":
        """Side-by-side concatenation of analog blocks with the same rate, t0 and length."""
        parts = [p for p in parts if p is not None]
        if not parts:
            raise ValueError("nothing to concatenate")
        first = parts[0]
        for p in parts[1:]:
            if p.rate != first.rate or p.n_samples != first.n_samples or abs(p.t0 - first.t0) > 1e-12:
                raise ValueError("analog blocks differ in rate, t0 or length")
        return Analogs(
            samples=np.concatenate([p.samples for p in parts], axis=1),
            channels=sum((p.channels for p in parts), ()),
            devices=sum((p.devices for p in parts), ()),
            units=sum((p.units for p in parts), ()),
            rate=first.rate,
            t0=first.t0,
        )


@dataclass(frozen=True, eq=False)
class Capture:
    """One trial: markers and analog channels on one clock, plus metadata.

    Attributes
    ----------
    markers : marker trajectories, or None (a sensor log has none)
    analogs : all analog channels (every device), or None
    metadata : free-form JSON-serialisable mapping: robot, layout id, seed, config,
        softsense version, ``sequence`` ("train"/"test") for simulated captures ...
    source : path the capture was read from, if any
    """

    markers: Markers | None = None
    analogs: Analogs | None = None
    metadata: Mapping[str, Any] = field(default_factory=dict)
    source: str | None = None

    @property
    def sensors(self) -> Analogs | None:
        """The LDR channels (device :data:`SENSOR_DEVICE`), or None."""
        return None if self.analogs is None else self.analogs.device(SENSOR_DEVICE)

    @property
    def actuation(self) -> Analogs | None:
        """Chamber pressures in Pa (device :data:`ACTUATION_DEVICE`), or None."""
        return None if self.analogs is None else self.analogs.device(ACTUATION_DEVICE)

    @property
    def loads(self) -> Analogs | None:
        """Payload (kg) and external forces (N) (device :data:`LOAD_DEVICE`), or None."""
        return None if self.analogs is None else self.analogs.device(LOAD_DEVICE)

    def with_metadata(self, **items: Any) -> "Capture":
        """A copy with metadata entries added or replaced."""
        md = dict(self.metadata)
        md.update(items)
        return replace(self, metadata=md)
