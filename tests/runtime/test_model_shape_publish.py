"""Model directory loading, shape evaluation, prediction messages."""

from __future__ import annotations

import json
import socket
import threading

import numpy as np
import pytest

from softsense.errors import FormatError, LayoutMismatchError
from softsense.runtime.model import check_layout, load_model
from softsense.runtime.predictor import ShapeEvaluator, local_grid_basis
from softsense.runtime.publish import (
    KIND_RIGID,
    KIND_SURFACE,
    PredictionPublisher,
    PredictionReceiver,
    decode_prediction,
    encode_prediction,
    receive_predictions,
)


def _windows(seed=0, b=5):
    return np.random.default_rng(seed).uniform(200, 800, (b, 10, 12)).astype(np.float32)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_torchscript_fnn_matches_numpy_forward(model_dirs):
    import torch

    m = load_model(model_dirs["fnn_rigid"])
    assert m.backend == "torchscript" and m.spec.n_channels == 12 and m.spec.window == 10
    ts = torch.jit.load(str(model_dirs["fnn_rigid"] / "model.ts"))
    sd = {k: v.numpy().astype(np.float64) for k, v in ts.state_dict().items()}
    x = _windows()
    z = (x - sd["x_mean"]) / sd["x_std"]
    h = 1 / (1 + np.exp(-(z.reshape(5, -1) @ sd["fc1.weight"].T + sd["fc1.bias"])))
    y = h @ sd["out.weight"].T + sd["out.bias"]
    y[:, :9] = np.tanh(y[:, :9])
    y = y * sd["y_std"] + sd["y_mean"]
    np.testing.assert_allclose(m.predict(x), y, rtol=1e-4, atol=1e-5)


def test_lstm_batch_equals_single(model_dirs):
    m = load_model(model_dirs["lstm_bezier"])
    x = _windows(1, 7)
    whole = m.predict(x)
    assert whole.shape == (7, 75)
    single = np.concatenate([m.predict(x[i:i + 1]) for i in range(7)])
    np.testing.assert_allclose(whole, single, rtol=1e-5, atol=1e-6)


def test_mvlr_npz(model_dirs):
    m = load_model(model_dirs["mvlr_rigid"])
    assert m.backend == "mvlr"
    with np.load(model_dirs["mvlr_rigid"] / "weights.npz") as z:
        a = {k: z[k] for k in z.files}
    x = _windows(2)
    xn = (x.astype(np.float64) - a["input_mean"]) / a["input_std"]
    y = (xn.reshape(5, -1) @ a["coef"].T + a["intercept"]) * a["output_std"] + a["output_mean"]
    np.testing.assert_allclose(m.predict(x), y, rtol=1e-10)


def test_mvlr_matches_learn_npz_predict(model_dirs):
    """The runtime's own MVLR reading equals softsense.learn's numpy predictor on the same npz."""
    npz_predict = pytest.importorskip("softsense.learn.npz_predict")
    m = load_model(model_dirs["mvlr_bezier"])
    with np.load(model_dirs["mvlr_bezier"] / "weights.npz") as z:
        a = {k: z[k] for k in z.files}
    x = _windows(3)
    np.testing.assert_allclose(m.predict(x), npz_predict.predict_npz(a, x), rtol=1e-12)


def test_bad_model_dirs(tmp_path, model_dirs):
    with pytest.raises(FormatError, match="model.json not found"):
        load_model(tmp_path)
    (tmp_path / "model.json").write_text("{not json")
    with pytest.raises(FormatError, match="JSON"):
        load_model(tmp_path)
    meta = json.loads((model_dirs["mvlr_rigid"] / "model.json").read_text())
    (tmp_path / "model.json").write_text(json.dumps(meta))
    with pytest.raises(FormatError, match="no model.ts, weights.npz"):
        load_model(tmp_path)
    np.savez(tmp_path / "weights.npz", coef=np.zeros((3, 4)), intercept=np.zeros(3))
    with pytest.raises(FormatError, match="coef"):
        load_model(tmp_path)
    meta["model_type"] = "svr"
    (tmp_path / "model.json").write_text(json.dumps(meta))
    with pytest.raises(FormatError):  # svr arrays missing (or npz_predict absent): fails at load
        load_model(tmp_path)
    m = load_model(model_dirs["fnn_rigid"])
    with pytest.raises(ValueError):
        m.predict(np.zeros((2, 10, 11)))


def test_check_layout_names_both(model_dirs):
    spec = load_model(model_dirs["mvlr_rigid"]).spec
    check_layout(spec, 12, None)
    check_layout(spec, 12, spec.channels)
    with pytest.raises(LayoutMismatchError, match=r"8 channels.*expects 12"):
        check_layout(spec, 8)
    swapped = list(spec.channels)
    swapped[0], swapped[1] = swapped[1], swapped[0]
    with pytest.raises(LayoutMismatchError, match=r"LDR02', 'LDR01.*LDR01', 'LDR02"):
        check_layout(spec, 12, swapped)


def test_runtime_import_does_not_import_training():
    import subprocess
    import sys

    code = ("import sys, softsense.runtime, softsense.runtime.commands, softsense.runtime.liveview;"
            "from softsense.runtime.model import load_model;"
            "bad=[m for m in sys.modules if m.startswith(('softsense.learn', 'torch', 'serial'))];"
            "print(bad); sys.exit(1 if bad else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


# --------------------------------------------------------------------------------------------
def _bezier_reference(ctrl, u, v):
    """de Casteljau in u then v (independent of the Bernstein basis)."""
    def casteljau(points, t):
        p = np.array(points, dtype=np.float64)
        while len(p) > 1:
            p = (1 - t) * p[:-1] + t * p[1:]
        return p[0]
    rows = np.array([casteljau(ctrl[i], v) for i in range(ctrl.shape[0])])
    return casteljau(rows, u)


def test_surface_grid_matches_de_casteljau():
    rng = np.random.default_rng(3)
    ev = ShapeEvaluator("bezier", (5, 4), (30, 30))
    ctrl = rng.normal(size=(2, 5, 4, 3))
    grid = ev.surface(ctrl.reshape(2, -1))
    assert grid.shape == (2, 30, 30, 3)
    u = np.linspace(0, 1, 30)
    for a, b in [(0, 0), (29, 29), (7, 13), (20, 3)]:
        np.testing.assert_allclose(grid[1, a, b], _bezier_reference(ctrl[1], u[a], u[b]), atol=1e-12)
    np.testing.assert_allclose(local_grid_basis((5, 4)), ev.basis, atol=1e-14)


def test_pose_projection():
    rng = np.random.default_rng(4)
    ev = ShapeEvaluator("rigid")
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    y = np.concatenate([q.ravel(), [0.01, 0.02, 0.06]])[None]
    R, T = ev.pose(y)
    np.testing.assert_allclose(R[0], q, atol=1e-12)  # a rotation is its own projection
    np.testing.assert_allclose(T[0], [0.01, 0.02, 0.06])
    noisy = q + 0.1 * rng.normal(size=(3, 3))
    R, _ = ev.pose(np.concatenate([noisy.ravel(), [0, 0, 0]])[None])
    np.testing.assert_allclose(R[0] @ R[0].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R[0]) == pytest.approx(1.0)


# --------------------------------------------------------------------------------------------
def test_message_roundtrip():
    rng = np.random.default_rng(5)
    raw = rng.normal(size=12)
    m = encode_prediction(kind=KIND_RIGID, seq=2**40, device_time_us=123, host_time_s=1.5, raw=raw,
                          R=np.eye(3), T=np.array([1.0, 2, 3]), flags=1, publish_time_s=2.5)
    assert len(m) == 48 + 96 + 96
    p = decode_prediction(m)
    assert (p.kind, p.flags, p.seq, p.device_time_us, p.host_time_s, p.publish_time_s) == (1, 1, 2**40, 123, 1.5, 2.5)
    np.testing.assert_array_equal(p.raw, raw)
    np.testing.assert_array_equal(p.R, np.eye(3))
    assert p.grid is None
    g = rng.normal(size=(30, 30, 3))
    m = encode_prediction(kind=KIND_SURFACE, seq=7, device_time_us=0, host_time_s=0.0, raw=raw[:6], grid=g)
    assert len(m) == 48 + 48 + 10800
    p = decode_prediction(m)
    np.testing.assert_allclose(p.grid, g, rtol=1e-6)
    assert p.R is None and p.grid.dtype == np.float32
    for bad in (b"", m[:-1], b"XXXX" + m[4:]):
        with pytest.raises(ValueError):
            decode_prediction(bad)


def test_udp_publish_and_receive():
    with PredictionReceiver(("127.0.0.1", 0)) as r:
        pub = PredictionPublisher(f"127.0.0.1:{r.addr[1]}")
        for k in range(5):
            pub.send(encode_prediction(kind=KIND_RIGID, seq=k, device_time_us=k, host_time_s=0.0,
                                       raw=np.zeros(12), R=np.eye(3), T=np.zeros(3)))
        r.sock.sendto(b"garbage", r.addr)
        got = r.recv(5, timeout=5)
        pub.close()
    assert [p.seq for p in got] == list(range(5))
    assert all(p.recv_time_s > 0 for p in got)


def test_receive_predictions_function():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("p", receive_predictions(("127.0.0.1", port), 2, 10)))
    t.start()
    pub = PredictionPublisher(("127.0.0.1", port))
    msg = encode_prediction(kind=KIND_RIGID, seq=1, device_time_us=0, host_time_s=0.0, raw=np.zeros(12),
                            R=np.eye(3), T=np.zeros(3))
    while t.is_alive() and len(out.get("p", [])) < 2:
        pub.send(msg)
        t.join(0.05)
    t.join()
    pub.close()
    assert len(out["p"]) == 2
