"""Format sniffing, read/write dispatch, summaries and the ``softsense inspect`` command."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from capture_helpers import make_capture

from softsense.capture import (DatasetInfo, Episode, SensorLogWriter, read_capture, sniff_format, summarize,
                               write_capture, write_dataset, write_nexus)
from softsense.errors import FormatError


def test_sniff_and_dispatch(tmp_path, capture):
    (csv_path,) = write_capture(capture, tmp_path / "a.csv")
    (c3d_path,) = write_capture(capture, tmp_path / "a.c3d")
    assert sniff_format(csv_path) == "nexus-csv" and sniff_format(c3d_path) == "c3d"
    for p in (csv_path, c3d_path):
        back = read_capture(p)
        assert back.markers.n_gaps == capture.markers.n_gaps
        assert back.analogs.n_samples == capture.analogs.n_samples
        assert back.metadata["robot"] == "joint"
    # blank lines before the title still sniff as Nexus
    text = csv_path.read_text()
    (tmp_path / "b.csv").write_text("\n,,,\n" + text)
    assert sniff_format(tmp_path / "b.csv") == "nexus-csv"
    with pytest.raises(ValueError):
        write_capture(capture, tmp_path / "a.txt")


def test_two_files_merged(tmp_path, capture):
    paths = write_nexus(capture, tmp_path / "s.csv", split=True)
    back = read_capture(list(reversed(paths)))
    assert back.markers is not None and back.analogs is not None


def test_unknown_format(tmp_path):
    p = tmp_path / "x.bin"
    p.write_bytes(b"\x00\x01garbage")
    with pytest.raises(FormatError, match="unknown capture format"):
        read_capture(p)


def test_summary_counts(tmp_path):
    cap = make_capture(seed=2, n_frames=20, n_markers=3, gaps=0)
    pos = cap.markers.positions.copy()
    pos[3, 0] = np.nan
    pos[3, 2] = np.nan
    pos[7, 1] = np.nan
    cap = type(cap)(markers=type(cap.markers)(pos, cap.markers.names, 100.0, 11), analogs=cap.analogs,
                    metadata=cap.metadata)
    (p,) = write_nexus(cap, tmp_path / "s.csv")
    s = summarize(p)
    assert s["sections"] == ["Devices", "Trajectories"]
    m, a = s["markers"], s["analogs"]
    assert (m["frames"], m["count"], m["gaps"], m["rows_with_gaps"], m["first_frame"]) == (20, 3, 3, 2, 11)
    assert m["time_span_s"] == [pytest.approx(0.1), pytest.approx(0.29)]
    assert (a["channel_count"], a["samples"], a["rate_hz"]) == (14, 200, 1000.0)
    assert a["devices"] == ["softsense LDR", "softsense Pressure"] and a["units"] == ["Pa", "counts"]
    json.dumps(s)  # JSON-ready


def test_summary_sensorlog_and_dataset(tmp_path):
    log = tmp_path / "s.log"
    with SensorLogWriter(log, ["LDR01", "LDR02"], rate=500.0) as w:
        for i in range(10):
            w.append(i * 0.002, i * 2000, i, [i, 2 * i])
    s = summarize(log)
    assert s["format"] == "sensorlog" and s["analogs"]["samples"] == 10 and s["markers"] is None
    info = DatasetInfo("joint", "rigid", (0, 0), 4, 500.0, 100.0, ("LDR01", "LDR02"), ("counts",) * 2,
                       tuple(f"y{i}" for i in range(12)), ("joint:B1",), None, {"tool": "test"})
    eps = [Episode(f"e{i}", split, np.zeros((n, 4, 2), np.float32), np.zeros((n, 12)), np.arange(n) * 0.01,
                   np.zeros((n, 1, 3)), "src", "train", 0)
           for i, (split, n) in enumerate([("train", 5), ("train", 3), ("test", 2)])]
    ds = write_dataset(tmp_path / "d.h5", info, eps)
    s = summarize(ds)
    assert s["format"] == "hdf5-dataset" and s["robot"] == "joint" and s["window"] == 4
    assert s["episodes"] == {"train": 2, "val": 0, "test": 1} and s["windows"] == {"train": 8, "val": 0, "test": 2}


def test_capture_is_a_leaf():
    code = ("import sys, softsense.capture; "
            "bad = [m for m in sys.modules if m.split('.')[:2] in (['softsense', s] for s in "
            "('sim', 'optics', 'shape', 'learn', 'runtime', 'assets', 'targets', 'synth', 'demo'))]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
