"""Virtual device on a pty: frame content, pacing invariants, unplug/replug, CSV mode."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
import serial

from softsense.capture.types import SENSOR_DEVICE, Analogs, Capture
from softsense.runtime.device import FrameSource, ReplaySource, SyntheticSource, VirtualDevice
from softsense.runtime.protocol import CsvDecoder, FrameDecoder


def _read(port: str, decoder, n_frames: int, timeout: float = 20.0):
    out = []
    with serial.Serial(port, timeout=0.05) as s:
        deadline = time.monotonic() + timeout
        while len(out) < n_frames and time.monotonic() < deadline:
            out += decoder.feed(s.read(4096))
    return out


def test_sources_are_deterministic_and_smooth():
    a = SyntheticSource(12, seed=3)
    assert isinstance(a, FrameSource)
    x = np.concatenate([a.next_block(5), a.next_block(995)])
    np.testing.assert_array_equal(x, SyntheticSource(12, seed=3).block(0, 1000))
    assert x.dtype == np.uint16 and x.shape == (1000, 12) and x.max() <= 1023
    assert np.abs(np.diff(x.astype(float), axis=0)).max() < 15  # smooth at 1 kHz
    assert not np.array_equal(x, SyntheticSource(12, seed=4).block(0, 1000))


def test_replay_source_from_capture_loops():
    samples = np.arange(30, dtype=float).reshape(10, 3) + 0.4
    cap = Capture(analogs=Analogs(samples, ("LDR01", "LDR02", "LDR03"), (SENSOR_DEVICE,) * 3,
                                  ("counts",) * 3, 1000.0))
    src = ReplaySource(cap)
    assert src.channels == ("LDR01", "LDR02", "LDR03")
    blk = np.concatenate([src.next_block(7), src.next_block(7)])
    np.testing.assert_array_equal(blk[:, 0], np.rint(samples[[*range(10), 0, 1, 2, 3], 0]))
    with pytest.raises(Exception, match="LDR"):
        ReplaySource(Capture())


def test_device_streams_source_frames(tmp_path):
    link = tmp_path / "ttySS"
    src = SyntheticSource(12, seed=11)
    with VirtualDevice(src, link=link) as dev:
        assert os.path.realpath(link) == dev.port
        frames = _read(str(link), FrameDecoder(12), 400)
    assert len(frames) >= 400
    seqs = np.array([f.seq for f in frames])
    assert np.all(np.diff(seqs) == 1)
    np.testing.assert_array_equal([f.device_time_us for f in frames], seqs * 1000)
    ref = SyntheticSource(12, seed=11).block(int(seqs[0]), len(frames))
    np.testing.assert_array_equal(np.stack([f.values for f in frames]), ref)
    assert not link.exists()  # closed: link removed


def test_unplug_and_replug(tmp_path):
    link = tmp_path / "ttySS"
    dev = VirtualDevice(SyntheticSource(4, seed=1), link=link).start()
    try:
        first_port = dev.port
        s = serial.Serial(str(link), timeout=0.05)
        dec = FrameDecoder(4)
        got = []
        while len(got) < 50:
            got += dec.feed(s.read(1024))
        dev.unplug()
        assert not link.exists()
        time.sleep(0.05)  # frames generated now are dropped by the unplugged device
        with pytest.raises((serial.SerialException, OSError)):
            for _ in range(100):
                got += dec.feed(s.read(1024))
        s.close()
        dev.replug()
        assert link.exists() and os.path.realpath(link) == dev.port
        after = _read(str(link), dec, 50)
        assert len(after) >= 50
        assert after[0].seq > got[-1].seq + 1  # frames while unplugged are lost ...
        assert dec.stats.lost_frames == after[0].seq - got[-1].seq - 1  # ... and counted
        assert dev.stats.dropped > 0 and dev.stats.plugs == 2
    finally:
        dev.close()
    del first_port


def test_csv_mode_device(tmp_path):
    src = SyntheticSource(3, seed=2, channels=("A", "B", "C"))
    with VirtualDevice(src, fmt="csv") as dev:
        dec = CsvDecoder()
        frames = _read(dev.port, dec, 1100)
    assert dec.channels == ("A", "B", "C")
    ref = SyntheticSource(3, seed=2).block(frames[0].seq, len(frames))
    np.testing.assert_array_equal(np.stack([f.values for f in frames]), ref)


def test_burst_catch_up_keeps_schedule():
    """A stalled loop sends the due frames in bursts; the total follows the clock, not the stalls."""
    sent = []
    dev = VirtualDevice(SyntheticSource(2, seed=0), rate=1000.0, on_write=lambda s, n, t: sent.append((s, n)))
    dev.replug()
    real_send = dev.send

    def slow_send(n):
        time.sleep(0.005)  # every write stalls 5 ms: frames must go out 5+ at a time
        return real_send(n)

    dev.send = slow_send
    t0 = time.monotonic()
    dev.run(duration=0.3)
    elapsed = time.monotonic() - t0
    dev.close()
    total = sum(n for _, n in sent) + dev.stats.dropped
    seqs = [s for s, _ in sent]
    assert seqs == sorted(seqs) and seqs[0] == 0
    assert dev.stats.bursts > 0
    # frames scheduled = floor(elapsed_at_last_iteration * rate) + 1: never more than the clock allows
    assert total <= int(elapsed * 1000) + 1


def test_replay_of_a_recorded_sensor_log(tmp_path):
    from softsense.capture import SensorLogWriter, read_capture
    from softsense.runtime.commands import main

    vals = SyntheticSource(12, seed=9).block(0, 50)
    path = tmp_path / "rec.sensorlog"
    with SensorLogWriter(path, [f"LDR{i + 1:02d}" for i in range(12)], rate=1000.0) as w:
        for k, v in enumerate(vals):
            w.append(k * 1e-3, k * 1000, k, v)
    src = ReplaySource(read_capture(path))
    np.testing.assert_array_equal(src.next_block(60), vals[np.arange(60) % 50])
    # the CLI streams it
    assert main(["device", "joint", "--replay", str(path), "--duration", "0.2"]) == 0
