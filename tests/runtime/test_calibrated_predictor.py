"""The live predictor predicts through a model directory's input_calibration (runtime imports
no training code: the record and its transform live in softsense.modelfile)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from softsense.modelfile import read_model, write_model_dir
from softsense.modelfile.onnx_backend import onnxruntime_available
from softsense.runtime.model import load_model, write_standin_model
from softsense.runtime.predictor import LivePredictor
from softsense.runtime.protocol import Frame
from softsense.runtime.serial_reader import RingBuffer

CH = [f"LDR{i:02d}" for i in range(1, 13)]


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("rt")
    plain = write_standin_model(root / "plain", kind="lstm", seed=4)
    mf = read_model(plain)
    info = {k: v for k, v in mf.info.items() if k != "files"}
    rng = np.random.default_rng(0)
    info["input_calibration"] = {"method": "rest", "channels": CH, "gain": [1.0] * 12,
                                 "offset": rng.uniform(-0.6, 0.6, 12).tolist(), "pivot": [0.0] * 12,
                                 "full_scale": 1024.0}
    data = mf.onnx_path.read_bytes() if mf.onnx_path is not None else None
    extra = {"onnx": lambda p: bool(p.write_bytes(data) or True)} if data is not None else None
    return plain, write_model_dir(root / "cal", info, mf.arrays, extra=extra)


def feed(pred, samples):
    ring = RingBuffer(256, 12)
    frames = [Frame(i, i * 1000, s.astype(np.uint16)) for i, s in enumerate(samples)]
    ring.append(frames, 0.0, 0.0)
    pred(ring, 0, len(frames), 0.0, 0.0)
    return pred.latest


@pytest.mark.parametrize("backend", ["numpy", "onnx"])
def test_live_predictor_applies_the_calibration(dirs, backend):
    if backend == "onnx" and not onnxruntime_available():
        pytest.skip("onnxruntime not installed")
    plain, cal = dirs
    samples = np.random.default_rng(1).integers(300, 800, size=(40, 12))
    m_cal, m_plain = load_model(cal, backend), load_model(plain, backend)
    got = feed(LivePredictor(m_cal), samples)
    c = read_model(cal).calibration
    want = m_plain.predict(c.transform(samples[-10:].astype(np.float64))[None])[0]
    np.testing.assert_allclose(got.raw, want, rtol=0, atol=1e-5)
    raw = feed(LivePredictor(m_plain), samples)
    assert np.abs(raw.raw - got.raw).max() > 1e-3  # the calibration changes the live prediction


def test_runtime_does_not_import_training_code():
    code = ("import sys; import softsense.runtime.model, softsense.runtime.predictor, softsense.modelfile.calibration; "
            "bad = [m for m in sys.modules if m.startswith('softsense.learn') or m == 'torch']; print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"
