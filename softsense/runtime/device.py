"""A virtual sensor board on a pseudo-terminal: streams protocol frames at real-time 1 kHz.

``VirtualDevice(source)`` opens a pty (``os.openpty``) in raw mode; programs open its slave
path (:attr:`VirtualDevice.port`, or a symlink made with ``link=``) like a USB serial port.
A paced loop sends frame ``k`` at ``t0 + k / rate`` (absolute schedule: no drift; after a
stall the due frames go out in one burst). If the pty's buffer is full (nobody reads), frames
are dropped and counted, as a board whose USB buffer overflows would; the sequence number
still advances, so the host sees the gap.

``unplug()`` closes the pty (readers get an I/O error, as for a pulled cable); ``replug()``
opens a new one and re-points the symlink, as a board that re-enumerates.

Sources implement :class:`FrameSource`: ``channels`` and ``next_block(n) -> (n, C) uint16``.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import threading
import time
import tty
from pathlib import Path
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from softsense.runtime.protocol import encode_csv_line, encode_frame

__all__ = ["FrameSource", "ReplaySource", "SyntheticSource", "VirtualDevice", "DeviceStats",
           "default_channels"]

log = logging.getLogger(__name__)


def default_channels(n: int = 12) -> tuple[str, ...]:
    """``("LDR01", ..., "LDRnn")``."""
    return tuple(f"LDR{i + 1:02d}" for i in range(n))


@runtime_checkable
class FrameSource(Protocol):
    """A source of sensor samples for the virtual device.

    channels : C channel names in stream order
    next_block(n) : (n, C) uint16 ADC counts, the next n samples (sources loop or never end)
    """

    channels: tuple[str, ...]

    def next_block(self, n: int) -> np.ndarray: ...


class ReplaySource:
    """Replays recorded LDR samples, looping at the end.

    samples : (T, C) counts (float ok; rounded and clipped to 0..65535), or a Capture (its
        ``sensors`` channels are used)
    """

    def __init__(self, samples, channels=None, *, loop: bool = True):
        if hasattr(samples, "sensors"):
            analogs = samples.sensors
            if analogs is None:
                from softsense.errors import LayoutMismatchError

                raise LayoutMismatchError("capture has no softsense LDR channels to replay")
            channels = analogs.channels if channels is None else channels
            samples = analogs.samples
        arr = np.asarray(samples, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[0] == 0:
            raise ValueError(f"samples must be (T, C) with T > 0, got {arr.shape}")
        self.samples = np.clip(np.rint(np.nan_to_num(arr)), 0, 65535).astype(np.uint16)
        self.channels = tuple(channels) if channels is not None else default_channels(arr.shape[1])
        self.loop = loop
        self._pos = 0

    def next_block(self, n: int) -> np.ndarray:
        t = self.samples.shape[0]
        if not self.loop:
            out = self.samples[self._pos:self._pos + n]
            self._pos += out.shape[0]
            if out.shape[0] < n:  # hold the last sample
                out = np.concatenate([out, np.repeat(self.samples[-1:], n - out.shape[0], axis=0)])
            return out
        idx = (self._pos + np.arange(n)) % t
        self._pos = (self._pos + n) % t
        return self.samples[idx]


def _uniform_noise(seed: int, ks: np.ndarray, c: int) -> np.ndarray:
    """(n, c) float64 in [-sqrt(3), sqrt(3)) (unit variance), a pure function of (seed, k, channel)."""
    with np.errstate(over="ignore"):
        z = (np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15)
             + ks.astype(np.uint64)[:, None] * np.uint64(0xBF58476D1CE4E5B9)
             + np.arange(c, dtype=np.uint64)[None, :] * np.uint64(0x94D049BB133111EB))
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    u = (z >> np.uint64(11)).astype(np.float64) / float(1 << 53)
    return (u - 0.5) * 2 * np.sqrt(3.0)


class SyntheticSource:
    """Seeded smooth signals: per channel a sum of 3 sines (0.1..2 Hz) around a base level,
    plus small white noise, in 10-bit ADC counts (0..1023).

    Sample k of channel c is a pure function of (seed, k, c), so a test can regenerate
    what the device sent: ``SyntheticSource(seed=s).block(k0, n)``.
    """

    def __init__(self, n_channels: int = 12, *, seed: int = 0, rate: float = 1000.0, noise: float = 2.0,
                 channels=None):
        rng = np.random.default_rng(seed)
        self.channels = tuple(channels) if channels is not None else default_channels(n_channels)
        c = len(self.channels)
        self.rate = float(rate)
        self.base = rng.uniform(300, 700, size=c)
        self.amp = rng.uniform(20, 100, size=(3, c))
        self.freq = rng.uniform(0.1, 2.0, size=(3, c))
        self.phase = rng.uniform(0, 2 * np.pi, size=(3, c))
        self.noise = float(noise)
        self.seed = int(seed)
        self._pos = 0

    def block(self, k0: int, n: int) -> np.ndarray:
        """Samples k0 .. k0+n-1: (n, C) uint16 counts (deterministic)."""
        t = (k0 + np.arange(n))[:, None, None] / self.rate
        x = self.base + (self.amp * np.sin(2 * np.pi * self.freq * t + self.phase)).sum(axis=1)
        if self.noise:
            # counter-based noise (splitmix64 of seed, sample, channel): any block size gives
            # the same samples
            x = x + self.noise * _uniform_noise(self.seed, k0 + np.arange(n), len(self.channels))
        return np.clip(np.rint(x), 0, 1023).astype(np.uint16)

    def next_block(self, n: int) -> np.ndarray:
        out = self.block(self._pos, n)
        self._pos += n
        return out


class DeviceStats(NamedTuple):
    """sent : frames written; dropped : frames not written (pty buffer full or unplugged);
    bursts : loop iterations that had to send more than one frame; plugs : ptys opened."""

    sent: int
    dropped: int
    bursts: int
    plugs: int


class VirtualDevice:
    """Stream frames from ``source`` on a pty at ``rate`` Hz.

    Parameters
    ----------
    source : a :class:`FrameSource`
    rate : samples per second (Hz)
    link : optional path of a symlink to the pty's slave (re-pointed on replug)
    fmt : "binary" (protocol frames) or "csv" (line mode; a ``# channels:`` line at open and every second)
    on_write : optional callback ``(seq_first, n, t_monotonic)`` after each write (benchmarks)
    seq0 : sequence number of the first frame
    """

    def __init__(self, source: FrameSource, *, rate: float = 1000.0, link: str | Path | None = None,
                 fmt: str = "binary", on_write=None, seq0: int = 0):
        if fmt not in ("binary", "csv"):
            raise ValueError("fmt must be 'binary' or 'csv'")
        self.source = source
        self.rate = float(rate)
        self.link = None if link is None else Path(link)
        self.fmt = fmt
        self.on_write = on_write
        self._seq = int(seq0)
        self._master: int | None = None
        self._slave: int | None = None
        self._pending = b""
        self.port: str | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sent = self._dropped = self._bursts = self._plugs = 0
        self._t0_us = 0

    # -- pty -------------------------------------------------------------------------------
    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no line discipline: bytes pass unchanged
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.port = os.ttyname(slave)
        self._plugs += 1
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + ".tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            os.symlink(self.port, tmp)
            os.replace(tmp, self.link)
        if self.fmt == "csv":
            self._write(self._csv_header())
        log.info("virtual device on %s", self.port)

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None
        self._pending = b""
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()

    def unplug(self) -> None:
        """Close the pty (readers see an I/O error); frames generated meanwhile are dropped."""
        with self._lock:
            self._close_pty()

    def replug(self) -> None:
        """Open a new pty (new slave path; the symlink is re-pointed)."""
        with self._lock:
            if self._master is None:
                self._open_pty()

    @property
    def plugged(self) -> bool:
        return self._master is not None

    @property
    def stats(self) -> DeviceStats:
        return DeviceStats(self._sent, self._dropped, self._bursts, self._plugs)

    # -- streaming -------------------------------------------------------------------------
    def _write(self, data: bytes) -> bool:
        """Non-blocking write; False (data dropped) if the pty is full or closed. The tail of a
        partially written write is kept and sent first next time, so frames are never cut."""
        if self._master is None:
            return False
        try:
            if self._pending:
                n = os.write(self._master, self._pending)
                self._pending = self._pending[n:]
                if self._pending:
                    return False
            n = os.write(self._master, data)
            if n < len(data):
                self._pending = data[n:]
            return True
        except BlockingIOError:
            return False
        except OSError as exc:
            if exc.errno in (errno.EIO, errno.EBADF):
                return False
            raise

    def _encode(self, seq0: int, block: np.ndarray) -> bytes:
        period_us = 1e6 / self.rate
        if self.fmt == "binary":
            return b"".join(encode_frame(seq0 + i, int(self._t0_us + (seq0 + i) * period_us), block[i])
                            for i in range(block.shape[0]))
        every = max(1, int(self.rate))  # CSV: re-announce the channels once a second
        out = []
        for i in range(block.shape[0]):
            if (seq0 + i) % every == 0:
                out.append(self._csv_header())
            out.append(encode_csv_line(seq0 + i, int(self._t0_us + (seq0 + i) * period_us), block[i]))
        return b"".join(out)

    def _csv_header(self) -> bytes:
        return ("# channels: " + ",".join(self.source.channels) + "\n").encode()

    def send(self, n: int) -> int:
        """Generate and write the next ``n`` frames now; returns the number written."""
        block = self.source.next_block(n)
        seq0 = self._seq
        self._seq += n
        data = self._encode(seq0, block)
        with self._lock:
            ok = self._write(data)
        t = time.monotonic()
        if ok:
            self._sent += n
            if self.on_write is not None:
                self.on_write(seq0, n, t)
            return n
        self._dropped += n
        return 0

    def run(self, duration: float | None = None) -> None:
        """Paced loop in the calling thread until :meth:`stop` (or ``duration`` seconds)."""
        if self._master is None and self._plugs == 0:
            self.replug()
        period = 1.0 / self.rate
        t0 = time.monotonic()
        done = 0
        max_burst = max(1, int(self.rate * 0.1))  # never more than 100 ms of frames at once
        while not self._stop.is_set():
            now = time.monotonic()
            if duration is not None and now - t0 >= duration:
                break
            due = int((now - t0) / period) + 1 - done
            if due > 0:
                n = min(due, max_burst)
                if n > 1:
                    self._bursts += 1
                self.send(n)
                done += n
                continue
            wait = t0 + done * period - time.monotonic()
            if wait > 0:
                time.sleep(wait)

    def start(self) -> "VirtualDevice":
        """Open the pty (if needed) and run the paced loop in a daemon thread."""
        if self._master is None:
            self.replug()
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, name="softsense-virtual-device", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    def close(self) -> None:
        self.stop()
        with self._lock:
            self._close_pty()

    def __enter__(self) -> "VirtualDevice":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
