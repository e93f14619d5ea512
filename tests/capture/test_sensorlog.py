"""Sensor log: write/read, crash-safety (truncated last line), malformed files."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from softsense.capture.sensorlog import SensorLogWriter, read_sensor_log
from softsense.capture.types import SENSOR_DEVICE
from softsense.errors import FormatError

CH = tuple(f"LDR{i:02d}" for i in range(1, 13))


def _write(path, n=50, seed=0, skip=()):
    rng = np.random.default_rng(seed)
    vals = rng.integers(0, 1024, size=(n, 12)).astype(float)
    with SensorLogWriter(path, CH, rate=1000.0, metadata={"port": "/dev/null"}) as w:
        for i in range(n):
            if i in skip:
                continue
            w.append(10.0 + i * 1e-3 + 3e-4, 5000 + 1000 * i, i, vals[i])
    return vals


def test_round_trip(tmp_path):
    p = tmp_path / "s.log"
    vals = _write(p, skip={7, 8})
    log = read_sensor_log(p)
    a = log.capture.analogs
    assert log.capture.markers is None
    assert a.devices == (SENSOR_DEVICE,) * 12 and a.channels == CH and a.units == ("counts",) * 12
    assert a.rate == 1000.0 and a.t0 == pytest.approx(5000e-6)
    keep = [i for i in range(50) if i not in (7, 8)]
    np.testing.assert_array_equal(a.samples, vals[keep])
    np.testing.assert_array_equal(log.seq, keep)
    np.testing.assert_array_equal(log.device_time_us, 5000 + 1000 * np.array(keep))
    np.testing.assert_allclose(log.host_time_s, 10.0003 + np.array(keep) * 1e-3, atol=1e-6)
    md = log.capture.metadata
    assert md["truncated_lines"] == 0 and md["missing_seq"] == 2 and md["port"] == "/dev/null"
    assert log.capture.sensors is not None


def test_readable_while_open(tmp_path):
    p = tmp_path / "live.log"
    w = SensorLogWriter(p, CH, rate=1000.0)
    w.append(0.0, 0, 0, range(12))
    w.append(0.001, 1000, 1, range(12))
    assert read_sensor_log(p).capture.analogs.n_samples == 2  # flushed, no close needed
    w.close()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(0, 10**6))
def test_truncated_last_line_ignored(tmp_path, cut_seed):
    p = tmp_path / "s.log"
    _write(p, n=20)
    data = p.read_bytes()
    header_end = data.index(b"\n", data.index(b"host_time_s")) + 1
    cut = header_end + cut_seed % (len(data) - header_end)
    p.write_bytes(data[:cut])
    log = read_sensor_log(p)
    full_lines = data[header_end:cut].count(b"\n")
    assert log.capture.analogs.n_samples == full_lines
    partial = data[:cut][-1:] != b"\n"
    assert log.capture.metadata["truncated_lines"] == int(partial)


def test_error_not_a_log(tmp_path):
    p = tmp_path / "x.log"
    p.write_text("hello\n")
    with pytest.raises(FormatError) as e:
        read_sensor_log(p)
    assert e.value.line == 1


def test_error_bad_middle_row(tmp_path):
    p = tmp_path / "s.log"
    _write(p, n=5)
    lines = p.read_text().split("\n")
    lines[5] = lines[5].replace(",", ",x", 1)
    p.write_text("\n".join(lines))
    with pytest.raises(FormatError) as e:
        read_sensor_log(p)
    assert e.value.line == 6


def test_error_short_middle_row(tmp_path):
    p = tmp_path / "s.log"
    _write(p, n=5)
    lines = p.read_text().split("\n")
    lines[4] = lines[4].rsplit(",", 1)[0]
    p.write_text("\n".join(lines))
    with pytest.raises(FormatError, match="column count") as e:
        read_sensor_log(p)
    assert e.value.line == 5


def test_error_bad_header_json(tmp_path):
    p = tmp_path / "s.log"
    p.write_text("# softsense-sensorlog 1\n# {oops\nhost_time_s,device_time_us,seq,a\n")
    with pytest.raises(FormatError) as e:
        read_sensor_log(p)
    assert e.value.line == 2


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=200), st.booleans())
def test_garbage_only_format_error(tmp_path, data, with_header):
    p = tmp_path / "g.log"
    head = b"# softsense-sensorlog 1\n# {\"channels\": [\"a\"], \"units\": [\"V\"], \"rate\": 10}\n" \
           b"host_time_s,device_time_us,seq,a\n"
    p.write_bytes((head if with_header else b"") + data)
    try:
        log = read_sensor_log(p)
    except FormatError:
        return
    assert log.capture.analogs.n_channels == 1
