"""calibrate-input end to end on a closed-form sensor world: a second build whose every channel's
LDR resistance is scaled (LED intensity, R10, placement: the multiplicative change of
softsense.learn.calibration) is undone by a rest calibration written into the model directory;
evaluate's estimator path, the runtime and fine-tuning all predict through it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from softsense import cli
from softsense.capture.sensorlog import SensorLogWriter
from softsense.learn.calibration import CalibratedModel, LogRCalibration
from softsense.learn.finetune import finetune
from softsense.learn.modeldir import load_model, save_model
from softsense.learn.models import make_model
from softsense.learn.spec import bezier_spec
from softsense.modelfile import read_model
from softsense.runtime.model import load_model as load_live

torch.set_num_threads(1)

N = 1024.0
RF = 10e3
CH = tuple(f"LDR{i:02d}" for i in range(1, 13))
SPEC = bezier_spec((2, 2))  # D = 12
_M = np.random.default_rng(0).normal(0, 0.5, size=(12, 3))
_P = np.random.default_rng(1).normal(size=(12, 3))
R0 = RF * np.exp(np.random.default_rng(2).normal(0, 0.3, size=12))  # nominal rest resistances
#: the second build: every channel's resistance x a (0.5 .. 2: LED bin x R10 batch x distance)
A = np.exp(np.random.default_rng(3).uniform(np.log(0.5), np.log(2.0), size=12))


def counts(z, a=1.0):
    """(n, 3) latent pose -> (n, 12) divider counts (closed form), resistance scaled by a."""
    r = R0 * a * np.exp(np.tanh(z) @ _M.T)
    return N * RF / (RF + r)


def world(n, seed, a=1.0, noise=0.7):
    rng = np.random.default_rng(seed)
    z = rng.uniform(-1, 1, size=(n, 3))
    c = counts(z, a)[:, None, :] + rng.normal(0, noise, size=(n, 3, 12))
    return np.round(c).astype(np.float32), 0.01 * np.tanh(z @ _P.T)


def write_log(path, samples):
    with SensorLogWriter(path, CH, rate=1000.0) as w:
        for i, v in enumerate(samples):
            w.append(1.0 + i * 1e-3, i * 1000, i, v)
    return path


def rest_samples(a, seed, n=3000):
    c = counts(np.zeros((1, 3)), a) + np.random.default_rng(seed).normal(0, 0.7, size=(n, 12))
    return np.round(c)


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("calin")
    x, y = world(2000, 10)
    xv, yv = world(400, 11)
    est = make_model("fnn", seed=0, max_epochs=40, patience=40, lr=3e-3, num_threads=1).fit(
        x, y, spec=SPEC, X_val=xv, Y_val=yv)
    info = {"robot": "joint", "channels": list(CH), "sensor_rate": 1000.0, "marker_rate": 100.0,
            "layout_id": None}
    model = save_model(est, root / "sim_model", info=info)
    real_rest = write_log(root / "rest.log", rest_samples(A, 20))
    ref_rest = write_log(root / "ref_rest.log", rest_samples(1.0, 21))
    rc = cli.main(["calibrate-input", str(model), "--rest", str(real_rest), "--reference", str(ref_rest),
                   "--out", str(root / "cal_model")])
    assert rc == 0
    return {"root": root, "model": model, "cal": root / "cal_model", "est": est}


def rms(a, b):
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def test_rest_calibration_undoes_a_per_channel_resistance_scale(dirs):
    x, y = world(1500, 30)
    xr, _ = world(1500, 30, a=A)  # the same poses and noise on the second build
    orig = load_model(dirs["model"])
    cal = load_model(dirs["cal"])
    assert isinstance(cal, CalibratedModel) and not isinstance(orig, CalibratedModel)
    ref = orig.predict(x)              # the original model on the original build
    unc = orig.predict(xr)             # ... on the second build, uncalibrated
    got = cal.predict(xr)              # the calibrated model on the second build
    d_unc, d_cal = rms(unc, ref), rms(got, ref)
    assert d_unc > 1e-3                         # the build difference matters (targets ~ 0.01 m)
    assert d_cal < 0.05 * d_unc                 # a clear improvement
    assert d_cal < 5e-5                         # and a bound: 0.05 mm RMS on 10 mm targets
    # the offsets are -ln(a) up to the rest noise (median of 3000 quantised samples)
    rec = read_model(dirs["cal"]).calibration
    np.testing.assert_allclose(rec.offset, -np.log(A), atol=0.01)
    assert rec.source["rest"].endswith("rest.log") and len(rec.source["rest_sha256"]) == 64
    assert rms(cal.predict(xr), y) < 1.5 * rms(ref, y) + 1e-4


def test_runtime_numpy_and_onnx_predict_through_the_calibration(dirs):
    xr, _ = world(64, 31, a=A)
    est = load_model(dirs["cal"])
    want = est.predict(xr)
    for backend in ("numpy", "onnx"):
        lm = load_live(dirs["cal"], backend)
        np.testing.assert_allclose(lm.predict(xr), want, rtol=0, atol=2e-6)
        assert "input calibration" in lm.backend_note
    # the uncalibrated directory's runtime model does not
    assert rms(load_live(dirs["model"], "numpy").predict(xr), want) > 1e-4


def test_finetune_of_a_calibrated_model_trains_on_calibrated_inputs(dirs, tmp_path):
    cal = load_model(dirs["cal"])
    xr, yr = world(600, 40, a=A)
    xt, yt = world(800, 41, a=A)
    e_cal = rms(cal.predict(xt), yt)
    ft, summ = finetune(cal, xr, yr, strategy="heads", epochs=20, seed=0)
    assert isinstance(ft, CalibratedModel) and ft.calibration == cal.calibration
    # trained on calibrated windows: the fine-tuned heads fit the calibrated inputs they are fed
    # (trained on raw windows they would be fed inputs they never saw and get worse)
    assert rms(ft.predict(xt), yt) < 1.1 * e_cal
    raw_inner, _ = finetune(cal.estimator, xr, yr, strategy="heads", epochs=20, seed=0)
    assert rms(raw_inner.predict(cal.calibration.transform(xt)), yt) > rms(ft.predict(xt), yt)
    # saved with its calibration record (source kept), and loads back calibrated
    out = save_model(ft, tmp_path / "ft", info={k: cal.model_info_[k] for k in
                                                ("robot", "channels", "sensor_rate", "marker_rate")})
    back = load_model(out)
    assert isinstance(back, CalibratedModel)
    assert read_model(out).calibration.source == read_model(dirs["cal"]).calibration.source
    np.testing.assert_allclose(back.predict(xt[:50]), ft.predict(xt[:50]), rtol=1e-5, atol=1e-7)


def test_identity_adapter_changes_nothing_of_a_calibrated_model(dirs):
    cal = load_model(dirs["cal"])
    xr, yr = world(200, 50, a=A)
    ft, summ = finetune(cal, xr, yr, strategy="adapter", epochs=1, lr=0.0)
    np.testing.assert_allclose(ft.predict(xr), cal.predict(xr), rtol=1e-5, atol=1e-7)


def test_guided_fit_recovers_a_gain_in_u():
    # a gamma change is a gain in u about the rest level: the rest offset alone cannot undo it
    rng = np.random.default_rng(60)
    z = rng.uniform(-1, 1, size=(4000, 3))
    u_sim = np.log(N / counts(z) - 1.0)
    g = rng.uniform(0.75, 1.3, size=12)
    b = rng.uniform(-0.3, 0.3, size=12)
    real = N / (1 + np.exp((u_sim - b) / g))
    cal = LogRCalibration.fit_guided(real, counts(z[::-1]), CH)
    np.testing.assert_allclose(cal.gain, g, rtol=0.02)
    np.testing.assert_allclose(cal.offset, b, atol=0.02)


def test_rest_calibration_on_the_simulated_joint_with_another_led_bin_and_ldr_batch(tmp_path):
    """The simulator's own light path: LEDs x1.4 brighter, LDRs x0.7 of R10 (per-unit spreads
    moved with their nominals, the same parts otherwise). The LDR model is not a pure power law
    (a dark resistance in parallel) and the ADC has per-unit offsets in counts, so the undo is
    not exact; it must still remove most of the difference, at every pose."""
    from softsense.modelfile import write_model_dir
    from softsense.runtime.model import write_standin_model
    from softsense.synth.episode import static_response

    rng = np.random.default_rng(0)
    P = np.vstack([np.zeros(3), rng.uniform(0, 30e3, (30, 3))])  # rest first, then 30 poses
    nominal = static_response("joint", P)
    other = {"sensors": {"led": {"intensity_cd": {"nominal": 0.42, "range": [0.294, 0.546]}},
                         "ldr": {"r10_kohm": {"nominal": 10.5, "range": [7.0, 14.0]}}}}
    build = static_response("joint", P, overrides=other)
    assert nominal.converged.all() and build.converged.all()
    cal = LogRCalibration.fit_rest(build.counts[0], nominal.counts[0], nominal.channels)
    d_unc = np.abs(build.counts - nominal.counts)
    d_cal = np.abs(cal.transform(build.counts) - nominal.counts)
    assert d_unc.mean() > 20                    # the second build reads tens of counts apart
    assert d_cal.mean() < 0.1 * d_unc.mean()    # calibrated: a tenth of that, or less
    assert d_cal.max() < 8                      # at every pose and channel (counts)
    # through a model directory: predictions on the calibrated second build ~ on the nominal
    plain = write_standin_model(tmp_path / "m", kind="fnn", seed=5)
    mf = read_model(plain)
    info = {k: v for k, v in mf.info.items() if k != "files"}
    info["input_calibration"] = cal.to_record()
    caldir = write_model_dir(tmp_path / "c", info, mf.arrays)
    win = lambda c: np.repeat(c[:, None, :], 10, axis=1)  # noqa: E731 - static windows
    ref = load_live(plain, "numpy").predict(win(nominal.counts))
    e_unc = rms(load_live(plain, "numpy").predict(win(build.counts)), ref)
    e_cal = rms(load_live(caldir, "numpy").predict(win(build.counts)), ref)
    assert e_cal < 0.15 * e_unc
