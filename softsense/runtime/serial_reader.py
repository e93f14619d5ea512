"""Read a sensor stream with pyserial in a thread, decode it, keep the recent samples in a ring.

:class:`SerialReader` opens the port, reads whatever bytes are available, decodes them
(:class:`~softsense.runtime.protocol.FrameDecoder` or the CSV line mode), appends the frames to
a preallocated :class:`RingBuffer` and calls the listeners *in the reader thread* (the live
predictor runs there, so no thread hop is added to the latency). If the port disappears or
errors (board unplugged, pty closed) it closes it and reopens it with exponential backoff
(50 ms doubling to 1 s) until :meth:`SerialReader.stop`.
"""

from __future__ import annotations

import logging
import select
import threading
import time
from typing import Callable, NamedTuple

import numpy as np

from softsense.runtime.protocol import CsvDecoder, DecoderStats, Frame, FrameDecoder

__all__ = ["RingBuffer", "SerialReader", "ReaderStats"]

log = logging.getLogger(__name__)


class RingBuffer:
    """Preallocated ring of the most recent samples (single writer; readers copy under a lock).

    Row ``k`` (the k-th sample appended since creation, 0-based; :attr:`count` appended so far)
    lives at index ``k % capacity``. Arrays:
    values (capacity, C) uint16 counts; seq (capacity,) int64; device_time_us (capacity,) int64;
    host_time_s (capacity,) float64 wall clock; mono_s (capacity,) float64 time.monotonic().
    """

    def __init__(self, capacity: int, n_channels: int):
        self.capacity = int(capacity)
        self.n_channels = int(n_channels)
        self.values = np.zeros((self.capacity, self.n_channels), np.uint16)
        self.seq = np.zeros(self.capacity, np.int64)
        self.device_time_us = np.zeros(self.capacity, np.int64)
        self.host_time_s = np.zeros(self.capacity, np.float64)
        self.mono_s = np.zeros(self.capacity, np.float64)
        self.count = 0
        self.lock = threading.Lock()

    def append(self, frames: list[Frame], host_time_s: float, mono_s: float) -> None:
        n = len(frames)
        if n == 0:
            return
        if n > self.capacity:
            frames = frames[-self.capacity:]
            self.count += n - self.capacity
            n = self.capacity
        idx = (self.count + np.arange(n)) % self.capacity
        with self.lock:
            if n == 1:
                f = frames[0]
                i = int(idx[0])
                self.values[i] = f.values
                self.seq[i] = f.seq
                self.device_time_us[i] = f.device_time_us
            else:
                self.values[idx] = np.stack([f.values for f in frames])
                self.seq[idx] = [f.seq for f in frames]
                self.device_time_us[idx] = [f.device_time_us for f in frames]
            self.host_time_s[idx] = host_time_s
            self.mono_s[idx] = mono_s
            self.count += n

    def windows(self, ends: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray]:
        """Windows of ``w`` samples ending at sample numbers ``ends`` (B,) (inclusive).

        Returns (x (B, w, C) uint16 counts oldest first, gap (B,) bool: the window's sequence
        numbers are not consecutive). Samples must still be in the ring (count - end <= capacity - w).
        """
        idx = (np.asarray(ends)[:, None] + np.arange(1 - w, 1)[None, :]) % self.capacity
        s = self.seq[idx]
        return self.values[idx], (s[:, -1] - s[:, 0]) != (w - 1)

    def last(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Copy of the last min(n, count) samples: (seq (n,) int64, values (n, C) uint16)."""
        with self.lock:
            n = min(n, self.count, self.capacity)
            idx = (self.count - n + np.arange(n)) % self.capacity
            return self.seq[idx].copy(), self.values[idx].copy()


class ReaderStats(NamedTuple):
    """connected : port open now; connects : successful opens; disconnects : errors/closures;
    frames : frames appended; layout_rejects : frames dropped because their channel count
    differed from the first frame's; decoder : the decoder's counters."""

    connected: bool
    connects: int
    disconnects: int
    frames: int
    layout_rejects: int
    decoder: DecoderStats


Listener = Callable[[RingBuffer, int, int, float, float], None]


class SerialReader:
    """Reader thread for ``port``.

    Parameters
    ----------
    port : device path (or a symlink to it)
    baudrate : for UART boards (ignored by USB CDC and ptys)
    fmt : "binary" or "csv"
    n_channels : expected channel count, or None (the first good frame fixes it)
    capacity : ring size in samples (default 10 s at 1 kHz)
    listeners : callables ``(ring, first, n, host_time_s, mono_s)`` called after ``n`` new samples
        (sample numbers ``first .. first+n-1``) were appended; exceptions are logged, not raised
    realtime : run the reader thread (and so the predictor) under SCHED_FIFO priority 10
        (Linux, needs root or CAP_SYS_NICE; otherwise a warning and normal scheduling). The
        thread blocks in select() between frames, so it uses little CPU; Linux's RT throttling
        bounds it anyway.
    """

    def __init__(self, port: str, *, baudrate: int = 2_000_000, fmt: str = "binary",
                 n_channels: int | None = None, capacity: int = 10_000, listeners: list[Listener] | None = None,
                 backoff_min: float = 0.05, backoff_max: float = 1.0, realtime: bool = False):
        if fmt not in ("binary", "csv"):
            raise ValueError("fmt must be 'binary' or 'csv'")
        self.port = port
        self.baudrate = baudrate
        self.fmt = fmt
        self.decoder = (FrameDecoder(n_channels) if fmt == "binary"
                        else CsvDecoder(n_channels, skip_first_line=True))  # we join mid-stream
        self.capacity = capacity
        self.ring: RingBuffer | None = RingBuffer(capacity, n_channels) if n_channels else None
        self.listeners: list[Listener] = list(listeners or [])
        self.realtime = realtime
        self.realtime_active = False
        self.backoff_min = backoff_min
        self.backoff_max = backoff_max
        self.first_frame = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._connected = False
        self._connects = 0
        self._disconnects = 0
        self._frames = 0
        self._rejects = 0
        self._ser = None

    @property
    def channels(self) -> tuple[str, ...] | None:
        """Channel names if the stream announced them (CSV ``# channels:`` line), else None."""
        return getattr(self.decoder, "channels", None)

    @property
    def n_channels(self) -> int | None:
        return None if self.ring is None else self.ring.n_channels

    @property
    def stats(self) -> ReaderStats:
        return ReaderStats(self._connected, self._connects, self._disconnects, self._frames, self._rejects,
                           self.decoder.stats)

    def start(self) -> "SerialReader":
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="softsense-serial-reader", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    # -- internals -------------------------------------------------------------------------
    def _open(self):
        import serial  # pyserial

        ser = serial.Serial(self.port, baudrate=self.baudrate, timeout=0)
        try:
            ser.reset_input_buffer()  # stale bytes from before we connected
        except Exception:  # noqa: BLE001 - not all ports support it
            pass
        return ser

    def _handle(self, frames: list[Frame], host_t: float, mono: float) -> None:
        if self.ring is None:
            c = frames[0].values.shape[0]
            self.ring = RingBuffer(self.capacity, c)
            self.decoder.n_channels = c
        c = self.ring.n_channels
        if any(f.values.shape[0] != c for f in frames):
            keep = [f for f in frames if f.values.shape[0] == c]
            self._rejects += len(frames) - len(keep)
            frames = keep
            if not frames:
                return
        first = self.ring.count
        self.ring.append(frames, host_t, mono)
        self._frames += len(frames)
        self.first_frame.set()
        for fn in tuple(self.listeners):
            try:
                fn(self.ring, first, len(frames), host_t, mono)
            except Exception:  # noqa: BLE001 - a listener must not kill the reader
                log.exception("listener failed")

    def _read_loop(self, ser) -> None:
        fd = ser.fileno() if hasattr(ser, "fileno") else None
        while not self._stop.is_set():
            if fd is not None:
                r, _, _ = select.select([fd], [], [], 0.1)
                if not r:
                    continue
                waiting = ser.in_waiting
                data = ser.read(waiting or 1)
                if not data:
                    raise OSError("port readable but returned no data (device disconnected)")
            else:  # pragma: no cover - non-POSIX ports
                ser.timeout = 0.1
                data = ser.read(max(1, ser.in_waiting))
                if not data:
                    continue
            mono, host_t = time.monotonic(), time.time()
            frames = self.decoder.feed(data)
            if frames:
                self._handle(frames, host_t, mono)

    def _set_realtime(self) -> None:
        import os

        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))  # this thread only
            self.realtime_active = True
        except (AttributeError, PermissionError, OSError) as exc:
            log.warning("cannot use real-time scheduling (%s); running with normal priority", exc)

    def _run(self) -> None:
        import serial

        if self.realtime:
            self._set_realtime()
        delay = self.backoff_min
        while not self._stop.is_set():
            try:
                ser = self._open()
            except (serial.SerialException, OSError, ValueError) as exc:
                log.debug("cannot open %s: %s", self.port, exc)
                self._stop.wait(delay)
                delay = min(delay * 2, self.backoff_max)
                continue
            self._ser = ser
            self._connected = True
            self._connects += 1
            log.info("connected to %s", self.port)
            delay = self.backoff_min
            try:
                self._read_loop(ser)
            except (serial.SerialException, OSError, ValueError) as exc:
                self._disconnects += 1
                log.warning("lost %s: %s; reconnecting", self.port, exc)
            finally:
                self._connected = False
                self._ser = None
                try:
                    ser.close()
                except Exception:  # noqa: BLE001
                    pass
                # drop a partial frame; keep the sequence history (the gap shows as lost frames)
                self.decoder.discard_partial()
