"""The sensor log: a stream recorded by softsense itself (the live runtime appends to it).

Format (text, UTF-8, ``\\n`` line ends, one sample per line, each line written and flushed
whole, so the file stays readable if the recording process dies mid-write)::

    # softsense-sensorlog 1
    # {"channels": ["LDR01", ...], "units": ["counts", ...], "rate": 1000.0,
    #   "device": "softsense LDR", "softsense_version": "...", "metadata": {...}}   (one line)
    host_time_s,device_time_us,seq,LDR01,...,LDR12
    12.000123,1000,0,512,...

* ``host_time_s``: host clock when the sample was received (seconds, float)
* ``device_time_us``: the device's timestamp (microseconds, integer)
* ``seq``: the device's sample counter (integer; gaps mean lost samples)
* channel values in ``units``

A last line without its newline (the writer died mid-line) is ignored and counted in the
capture metadata (``truncated_lines``); any other malformed line is a :class:`FormatError`.
"""

from __future__ import annotations

import io
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from softsense import __version__
from softsense.capture.types import SENSOR_DEVICE, Analogs, Capture
from softsense.errors import FormatError

__all__ = ["SensorLogWriter", "SensorLog", "read_sensor_log", "is_sensor_log", "SENSORLOG_MAGIC"]

SENSORLOG_MAGIC = "# softsense-sensorlog 1"
_FIXED = ("host_time_s", "device_time_us", "seq")


class SensorLog(NamedTuple):
    """A sensor log read back.

    capture : Capture whose ``analogs`` is the device (default "softsense LDR") at the
        nominal rate, one row per logged sample in file order, ``t0`` = first device
        timestamp (s); no markers. Metadata: the log's header fields plus
        ``truncated_lines`` and ``missing_seq`` (samples lost according to ``seq``).
    host_time_s : (N,) float64, seconds, host clock
    device_time_us : (N,) int64, microseconds, device clock
    seq : (N,) int64 sample counter
    """

    capture: Capture
    host_time_s: np.ndarray
    device_time_us: np.ndarray
    seq: np.ndarray


class SensorLogWriter:
    """Append samples to a sensor log, one flushed line per sample.

    Parameters
    ----------
    path : file to create (an existing file is replaced)
    channels : C channel names
    rate : nominal sample rate, Hz
    units : C unit strings (default ``"counts"`` for every channel)
    device : device name of the channels (default :data:`SENSOR_DEVICE`)
    metadata : JSON-serialisable extra header fields (robot, port, firmware ...)
    flush_every : flush after this many samples (1 = every line)
    """

    def __init__(self, path: str | Path, channels: Sequence[str], *, rate: float,
                 units: Sequence[str] | None = None, device: str = SENSOR_DEVICE,
                 metadata: dict[str, Any] | None = None, flush_every: int = 1):
        self.path = Path(path)
        self.channels = tuple(str(c) for c in channels)
        if not self.channels:
            raise ValueError("at least one channel")
        for c in self.channels:
            if "," in c or "\n" in c or c in _FIXED or c.strip() != c or not c:
                raise ValueError(f"bad channel name {c!r}")
        self.units = tuple(units) if units is not None else ("counts",) * len(self.channels)
        if len(self.units) != len(self.channels):
            raise ValueError("one unit per channel")
        if not rate > 0:
            raise ValueError("rate must be positive")
        self.rate = float(rate)
        self.flush_every = max(1, int(flush_every))
        self._n = 0
        header = {"channels": list(self.channels), "units": list(self.units), "rate": self.rate,
                  "device": device, "softsense_version": __version__, "metadata": metadata or {}}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "w", encoding="utf-8", newline="\n")
        self._fh.write(f"{SENSORLOG_MAGIC}\n# {json.dumps(header, sort_keys=True)}\n")
        self._fh.write(",".join(_FIXED + self.channels) + "\n")
        self._fh.flush()
        self._fmt = "%.6f,%d,%d" + ",%.10g" * len(self.channels) + "\n"

    def append(self, host_time_s: float, device_time_us: int, seq: int, values: Sequence[float]) -> None:
        """Write one sample: host time (s), device time (µs), counter, C values (one line)."""
        if self._fh is None:
            raise ValueError("sensor log is closed")
        vals = tuple(float(v) for v in values)
        if len(vals) != len(self.channels):
            raise ValueError(f"{len(vals)} values for {len(self.channels)} channels")
        self._fh.write(self._fmt % ((float(host_time_s), int(device_time_us), int(seq)) + vals))
        self._n += 1
        if self._n % self.flush_every == 0:
            self._fh.flush()

    @property
    def n_samples(self) -> int:
        return self._n

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> "SensorLogWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def is_sensor_log(path: str | Path) -> bool:
    """True if the file's first line is the sensor-log magic line (never raises)."""
    try:
        with open(path, "rb") as fh:
            return fh.readline(64).rstrip(b"\r\n") == SENSORLOG_MAGIC.encode()
    except OSError:
        return False


def read_sensor_log(path: str | Path) -> SensorLog:
    """Read a sensor log (see the module docstring for the format)."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise FormatError(path, f"cannot read file: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise FormatError(path, "not UTF-8 text", expected="a softsense sensor log") from exc
    lines = text.split("\n")
    complete_end = text.endswith("\n")
    last_partial = lines.pop()  # "" if the file ends with a newline
    if not lines or lines[0].rstrip("\r") != SENSORLOG_MAGIC:
        raise FormatError(path, "not a softsense sensor log", line=1, expected=repr(SENSORLOG_MAGIC))
    if len(lines) < 3:
        raise FormatError(path, "sensor log header is truncated", line=len(lines) + 1,
                          expected="a '# {json}' line and the column header")
    try:
        if not lines[1].startswith("# "):
            raise ValueError("no '# ' prefix")
        hdr = json.loads(lines[1][2:])
        channels = tuple(str(c) for c in hdr["channels"])
        units = tuple(str(u) for u in hdr["units"])
        rate = float(hdr["rate"])
        device = str(hdr.get("device", SENSOR_DEVICE))
        if len(units) != len(channels) or not channels or not rate > 0:
            raise ValueError("channels/units/rate inconsistent")
    except (ValueError, KeyError, TypeError) as exc:
        raise FormatError(path, f"bad sensor log header: {exc}", line=2,
                          expected='# {"channels": [...], "units": [...], "rate": Hz, ...}') from None
    cols = lines[2].rstrip("\r").split(",")
    if tuple(cols) != _FIXED + channels:
        raise FormatError(path, "column header does not match the channels", line=3,
                          expected=",".join(_FIXED + channels))
    data_lines = lines[3:]
    truncated = 0 if complete_end or last_partial == "" else 1
    ncols = 3 + len(channels)
    counts = np.fromiter((ln.count(",") for ln in data_lines), dtype=np.int64, count=len(data_lines)) + 1
    bad = np.flatnonzero(counts != ncols)
    if bad.size:
        r = int(bad[0])
        raise FormatError(path, f"mismatched column count ({counts[r]} cells)", line=4 + r,
                          expected=f"{ncols} cells")
    if data_lines:
        try:
            arr = np.loadtxt(io.StringIO("\n".join(data_lines)), delimiter=",", dtype=np.float64,
                             comments=None, ndmin=2)
        except ValueError:
            arr = None
        if arr is None or arr.shape != (len(data_lines), ncols) or not np.isfinite(arr[:, :3]).all():
            for r, ln in enumerate(data_lines):
                try:
                    v = [float(c) for c in ln.split(",")]
                    if not all(np.isfinite(v[:3])):
                        raise ValueError
                except ValueError:
                    raise FormatError(path, "non-numeric or non-finite cell", line=4 + r,
                                      expected="host_time_s,device_time_us,seq,values...") from None
            raise FormatError(path, "unparsable data")  # pragma: no cover - loadtxt and float disagree
    else:
        arr = np.zeros((0, ncols))
    dev_us = arr[:, 1].astype(np.int64)
    seq = arr[:, 2].astype(np.int64)
    missing = int(np.clip(np.diff(seq) - 1, 0, None).sum()) if len(seq) > 1 else 0
    md = dict(hdr.get("metadata") or {})
    md.update({"sensorlog_device": device, "nominal_rate": rate, "truncated_lines": truncated,
               "missing_seq": missing, "log_softsense_version": hdr.get("softsense_version")})
    t0 = float(dev_us[0]) * 1e-6 if len(dev_us) else 0.0
    analogs = Analogs(arr[:, 3:], channels, (device,) * len(channels), units, rate, t0)
    cap = Capture(markers=None, analogs=analogs, metadata=md, source=str(path))
    return SensorLog(capture=cap, host_time_s=arr[:, 0].copy(), device_time_us=dev_us, seq=seq)
