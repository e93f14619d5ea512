"""The input_calibration record of a model directory: round trip, checks, every inference path
applies it (numpy and ONNX alike), old directories load unchanged."""

from __future__ import annotations

import json

import numpy as np
import pytest

from softsense.errors import FormatError
from softsense.modelfile import make_backend, read_info, read_model, write_model_dir
from softsense.modelfile.calibration import calibrate_counts, calibration_from_record, counts_to_u, u_to_counts
from softsense.modelfile.onnx_backend import onnxruntime_available
from softsense.runtime.model import write_standin_model

CH = tuple(f"LDR{i:02d}" for i in range(1, 13))


def record(seed=0, method="rest"):
    rng = np.random.default_rng(seed)
    return {"method": method, "channels": list(CH), "gain": rng.uniform(0.7, 1.4, 12).tolist(),
            "offset": rng.uniform(-0.5, 0.5, 12).tolist(), "pivot": rng.uniform(-1, 1, 12).tolist(),
            "full_scale": 1024.0, "uncalibrated": ["LDR03"], "source": {"rest": "rest.log"}}


def calibrated_copy(src, dst, rec):
    mf = read_model(src)
    info = {k: v for k, v in mf.info.items() if k != "files"}
    info["input_calibration"] = rec
    extra = None
    if mf.onnx_path is not None:
        data = mf.onnx_path.read_bytes()
        extra = {"onnx": lambda p: bool(p.write_bytes(data) or True)}
    return write_model_dir(dst, info, mf.arrays, extra=extra)


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("cal")
    out = {}
    for kind in ("fnn", "lstm", "mvlr"):
        plain = write_standin_model(root / kind, kind=kind, seed=3)
        out[kind] = plain
        out[f"{kind}_cal"] = calibrated_copy(plain, root / f"{kind}_cal", record(1))
    return out


def windows(n=16, seed=5):
    rng = np.random.default_rng(seed)
    return rng.uniform(20, 1000, size=(n, 10, 12)).astype(np.float32)


def test_record_round_trips_through_save_and_load(dirs):
    rec = record(1)
    info = read_info(dirs["fnn_cal"])
    cal = read_model(dirs["fnn_cal"]).calibration
    assert info["input_calibration"]["gain"] == pytest.approx(rec["gain"], rel=0, abs=0)
    assert cal.channels == CH and cal.uncalibrated == ("LDR03",) and cal.method == "rest"
    assert cal.source == {"rest": "rest.log"}
    np.testing.assert_array_equal(cal.gain, rec["gain"])
    np.testing.assert_array_equal(cal.offset, rec["offset"])
    np.testing.assert_array_equal(cal.pivot, rec["pivot"])
    # a directory without the record (every older one) has none and predicts unchanged
    assert read_model(dirs["fnn"]).calibration is None
    assert "input_calibration" not in read_info(dirs["fnn"])


def test_transform_is_the_documented_formula():
    rec = record(2)
    g, o, p = (np.asarray(rec[k]) for k in ("gain", "offset", "pivot"))
    x = windows(4).astype(np.float64)
    u = np.log(1024.0 / x - 1.0)
    want = 1024.0 / (1.0 + np.exp(g * (u - p) + p + o))
    np.testing.assert_allclose(calibrate_counts(x, g, o, p), want, rtol=1e-12)
    # identity parameters give the input back; the map is monotone in the counts
    np.testing.assert_allclose(calibrate_counts(x, np.ones(12), np.zeros(12), np.zeros(12)), x, rtol=1e-12)
    c = np.linspace(1, 1023, 500)[:, None].repeat(12, 1)
    assert (np.diff(calibrate_counts(c, g, o, p), axis=0) > 0).all()
    np.testing.assert_allclose(u_to_counts(counts_to_u(c)), c, rtol=1e-12)


@pytest.mark.parametrize("kind", ["fnn", "lstm", "mvlr"])
def test_numpy_backend_applies_the_calibration(dirs, kind):
    x = windows()
    cal = read_model(dirs[f"{kind}_cal"]).calibration
    plain = make_backend(read_model(dirs[kind]), "numpy").fn
    calb = make_backend(read_model(dirs[f"{kind}_cal"]), "numpy")
    assert "input calibration" in calb.note
    np.testing.assert_allclose(calb.fn(x), plain(cal.transform(x)), rtol=1e-12, atol=1e-12)
    assert np.abs(calb.fn(x) - plain(x)).max() > 1e-4  # and it does change the predictions


@pytest.mark.skipif(not onnxruntime_available(), reason="onnxruntime not installed")
@pytest.mark.parametrize("kind", ["fnn", "lstm"])
def test_numpy_onnx_parity_with_calibration(dirs, kind):
    mf = read_model(dirs[f"{kind}_cal"])
    x = windows(32, seed=9)
    a = make_backend(mf, "numpy").fn(x)
    b = make_backend(mf, "onnx").fn(x)
    for xb in (x[:1], x[1:2]):  # the single-window (io-binding) path too
        np.testing.assert_allclose(make_backend(mf, "onnx").fn(xb), make_backend(mf, "numpy").fn(xb),
                                   rtol=0, atol=1e-4 * max(1.0, float(np.abs(a).max())))
    assert np.abs(a - b).max() <= 1e-4 * max(1.0, float(np.abs(a).max()))


@pytest.mark.parametrize("bad,what", [
    (lambda r: r.update(channels=r["channels"][::-1]), "differ from the model"),
    (lambda r: r["gain"].__setitem__(0, -1.0), "gain is <= 0"),
    (lambda r: r["offset"].__setitem__(2, float("nan")), "offset is not 12 finite"),
    (lambda r: r.update(pivot=r["pivot"][:5]), "pivot is not 12"),
    (lambda r: r.update(full_scale=0), "full_scale"),
    (lambda r: r.update(method="magic"), "method"),
    (lambda r: r.update(uncalibrated=["LDR99"]), "uncalibrated"),
    (lambda r: r.pop("gain"), "missing field 'gain'"),
])
def test_bad_records_are_refused_naming_model_json(dirs, tmp_path, bad, what):
    d = tmp_path / "m"
    calibrated_copy(dirs["fnn"], d, record(1))
    info = json.loads((d / "model.json").read_text())
    rec = info["input_calibration"]
    bad(rec)
    (d / "model.json").write_text(json.dumps(info, allow_nan=True))
    with pytest.raises(FormatError) as ei:
        read_model(d)
    assert "model.json" in str(ei.value) and what in str(ei.value) and "input_calibration" in str(ei.value)


def test_record_checker_accepts_without_model_channels():
    cal = calibration_from_record(record(4))
    assert len(cal.gain) == 12


def test_a_calibrated_directory_is_format_version_2(dirs, tmp_path):
    # a reader of version 1 only would predict without the calibration: it must refuse the file
    assert read_info(dirs["fnn_cal"])["format_version"] == 2
    assert read_info(dirs["fnn"])["format_version"] == 1
    for version, rec, what in ((1, record(1), "format_version 1 with"), (2, None, "format_version 2 without")):
        d = tmp_path / f"v{version}"
        calibrated_copy(dirs["fnn"], d, record(1))
        info = json.loads((d / "model.json").read_text())
        info["format_version"] = version
        if rec is None:
            info.pop("input_calibration")
        (d / "model.json").write_text(json.dumps(info))
        with pytest.raises(FormatError, match=what):
            read_model(d)
