"""The guided calibration sequence file: round trip and parser robustness (hypothesis), and the
rest checks on recordings."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from softsense.errors import FormatError, LayoutMismatchError, SoftsenseError
from softsense.learn.calibrate_commands import (SEQUENCE_MAGIC, Recording, check_rest, guided_sequence,
                                                read_sequence, saturated_channels, write_sequence)

CH = tuple(f"LDR{i:02d}" for i in range(1, 5))


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 5), steps=st.integers(1, 12), seed=st.integers(0, 2 ** 32 - 1))
def test_sequence_round_trip(tmp_path_factory, n, steps, seed):
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.01, 100, steps)
    p = rng.uniform(0, 200e3, (steps, n))
    path = tmp_path_factory.mktemp("s") / "seq.csv"
    write_sequence(path, d, p, robot="r", layout_id=None)
    d2, p2 = read_sequence(path, n)
    np.testing.assert_allclose(d2, d, rtol=1e-9)
    np.testing.assert_allclose(p2, p, rtol=1e-9, atol=1e-6)
    with pytest.raises(LayoutMismatchError):
        read_sequence(path, n + 1)


@settings(max_examples=80, deadline=None)
@given(body=st.lists(st.text(alphabet="0123456789.,-eE abcP_kPa#\t", max_size=40), max_size=6))
def test_sequence_parser_gives_a_format_error_or_a_sequence(tmp_path_factory, body):
    path = tmp_path_factory.mktemp("f") / "seq.csv"
    path.write_text("\n".join([SEQUENCE_MAGIC, *body]) + "\n")
    try:
        d, p = read_sequence(path)
    except SoftsenseError as exc:
        assert "seq.csv" in str(exc)
    else:
        assert (d > 0).all() and np.isfinite(p).all() and p.shape[0] == d.shape[0]


def test_sequence_shape():
    d, p = guided_sequence(3, 30e3, hold_s=2.0, rest_s=1.0)
    assert p.shape == (1 + 3 * 5 + 3 * 2, 3) and d.sum() == pytest.approx(1 + 3 * (8 + 1) + 3 * 3)
    assert (p <= 30e3).all() and (p[np.count_nonzero(p, axis=1) == 2] == 15e3).sum() == 6
    d1, p1 = guided_sequence(1, 6e3)
    assert p1.shape[1] == 1 and p1.max() == 6e3
    with pytest.raises(SoftsenseError):
        guided_sequence(3, 30e3, levels=[0.5, 1.5])


def rec(x, rate=1000.0, pressures=None, payload=None):
    return Recording(__import__("pathlib").Path("r.log"), np.asarray(x, float), rate, pressures, payload,
                     ("P1",) if pressures is not None else ())


def test_rest_checks():
    rng = np.random.default_rng(0)
    x = 500 + rng.normal(0, 1.75, (3000, 4))  # the highest randomised ADC noise: still a rest
    check_rest(rec(np.round(x)), CH, 1024.0)
    with pytest.raises(FormatError, match="moves by"):
        y = x.copy()
        y[1500:, 2] += 8.0  # a step of 8 counts
        check_rest(rec(y), CH, 1024.0)
    with pytest.raises(FormatError, match="reaches 2.00 kPa"):
        check_rest(rec(x, pressures=np.full((3000, 1), 2e3)), CH, 1024.0)
    check_rest(rec(x, pressures=rng.normal(0, 200, (3000, 1))), CH, 1024.0)
    with pytest.raises(FormatError, match="payload 50 g"):
        check_rest(rec(x, payload=np.full(3000, 0.05)), CH, 1024.0)
    with pytest.raises(FormatError, match="0.50 s"):
        check_rest(rec(x[:500]), CH, 1024.0)
    # a saturated channel does not count as moving; saturation at either rail
    y = x.copy()
    y[:, 1] = np.where(rng.random(3000) < 0.5, 1023, 1020)
    check_rest(rec(y), CH, 1024.0)
    assert saturated_channels(np.array([0.0, 2.0, 3.0, 1021.0]), CH, 1024.0) == ["LDR01", "LDR02", "LDR04"]
