"""The firmware's C framing (firmware/softsense_frame.c) agrees with the Python codec on the
shared vectors (firmware/test_vectors.txt). Skips when gcc/make are absent."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from softsense.runtime.protocol import FrameDecoder, encode_frame

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware"
VECTORS = FIRMWARE / "test_vectors.txt"


@pytest.fixture(scope="module")
def driver(tmp_path_factory) -> Path:
    if shutil.which("gcc") is None or shutil.which("make") is None:
        pytest.skip("gcc or make not found: cannot build the firmware's C framing on this host")
    build = tmp_path_factory.mktemp("fwbuild")
    subprocess.run(["make", "-s", "-C", str(FIRMWARE), "CC=gcc", f"BUILD={build}"], check=True,
                   capture_output=True, text=True)
    return build / "ss_test_driver"


def _vectors():
    f_lines, streams = [], []
    for line in VECTORS.read_text().splitlines():
        parts = line.split()
        if not parts or parts[0] == "#":
            continue
        if parts[0] == "F":
            seq, t, n = int(parts[1]), int(parts[2]), int(parts[3])
            f_lines.append((seq, t, [int(v) for v in parts[4:4 + n]], parts[4 + n]))
        elif parts[0] == "S":
            streams.append([int(parts[1]), bytes.fromhex(parts[2]), None])
        elif parts[0] == "X":
            streams[-1][2] = tuple(int(x) for x in parts[1:4])
    return f_lines, streams


def test_vectors_file_is_regenerated_by_its_script():
    out = subprocess.run([sys.executable, str(FIRMWARE / "make_test_vectors.py")], check=True,
                         capture_output=True, text=True).stdout
    assert out == VECTORS.read_text(), "firmware/test_vectors.txt is stale: run make -C firmware vectors"


def test_python_codec_matches_vectors():
    f_lines, streams = _vectors()
    assert len(f_lines) >= 20 and len(streams) >= 10
    for seq, t, vals, hexframe in f_lines:
        assert encode_frame(seq, t, vals).hex() == hexframe
    for fixed, data, expect in streams:
        dec = FrameDecoder(fixed or None)
        dec.feed(data)
        s = dec.stats
        assert (s.good, s.crc_errors, s.bytes_skipped) == expect


def test_c_framing_matches_python(driver):
    f_lines, streams = _vectors()
    res = subprocess.run([str(driver)], input=VECTORS.read_text(), capture_output=True, text=True, check=True)
    lines = res.stdout.splitlines()
    assert lines[0] == "CHECK 29b1"  # CRC-16/CCITT-FALSE check value in C
    enc = [ln[2:] for ln in lines if ln.startswith("F ")]
    assert enc == [h for *_, h in f_lines]
    # decoded frames, stream by stream
    blocks, cur = [], []
    for ln in lines:
        if ln.startswith("D "):
            p = [int(x) for x in ln.split()[1:]]
            cur.append((p[0], p[1], p[3:3 + p[2]]))
        elif ln.startswith("E "):
            blocks.append((cur, tuple(int(x) for x in ln.split()[1:])))
            cur = []
    assert len(blocks) == len(streams)
    for (c_frames, c_counts), (fixed, data, expect) in zip(blocks, streams):
        dec = FrameDecoder(fixed or None)
        py = [(f.seq % 65536, f.device_time_us % 2**32, f.values.tolist()) for f in dec.feed(data)]
        assert c_frames == py
        s = dec.stats
        assert c_counts == (s.good, s.crc_errors, s.bytes_skipped) == expect


def test_c_decoder_on_clean_long_stream(driver, tmp_path):
    rng = np.random.default_rng(5)
    vals = rng.integers(0, 1024, (300, 12))
    data = b"".join(encode_frame(65500 + i, i * 1000, v) for i, v in enumerate(vals))
    res = subprocess.run([str(driver)], input=f"S 12 {data.hex()}\n", capture_output=True, text=True, check=True)
    d = [ln for ln in res.stdout.splitlines() if ln.startswith("D ")]
    assert len(d) == 300
    assert [int(ln.split()[1]) for ln in d] == [(65500 + i) % 65536 for i in range(300)]
    np.testing.assert_array_equal(np.array([[int(x) for x in ln.split()[4:]] for ln in d]), vals)
