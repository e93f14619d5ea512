"""Models: each learns a synthetic function to a stated error; parity of fast paths; determinism."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from softsense.errors import ConfigError, LayoutMismatchError
from softsense.learn.models import MODEL_TYPES, _rotvec_to_matrix, make_model, synthetic_problem
from softsense.learn.spec import bezier_spec, make_spec, rigid_spec, spec_from_info

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

# One problem for all learners: 3000 training windows, targets depend nonlinearly on the last
# sample's latent state and linearly on the within-window slope (softsense.learn.models).
TRAIN = synthetic_problem(3000, target_type="rigid", seed=1)
VAL = synthetic_problem(500, target_type="rigid", seed=2)
TEST = synthetic_problem(1000, target_type="rigid", seed=3)
_SD = TEST.Y.std(0)


def rel_rmse(Y_hat: np.ndarray) -> tuple[float, float]:
    """(max over outputs, RMS over outputs) of RMSE / std of the test targets."""
    r = np.sqrt((((Y_hat - TEST.Y) / _SD) ** 2).mean(0))
    return float(r.max()), float(np.sqrt((r ** 2).mean()))


def slope_blind_oracle() -> tuple[float, float]:
    """Error of the exact target function evaluated with the slope set to 0 (the best a model
    that ignores the window's history can roughly do)."""
    z = TEST.latent
    R = _rotvec_to_matrix(0.5 * np.sin(1.5 * z))
    T = 0.01 * (z + 0.5 * z ** 2)
    return rel_rmse(np.hstack([R.reshape(-1, 9), T]))


@pytest.fixture(scope="module")
def fitted():
    """All model types fitted once on the shared problem."""
    params = {
        "lstm": dict(max_epochs=40, patience=40, batch_size=32, lr=5e-3, num_threads=1),
        "fnn": dict(max_epochs=60, patience=60, batch_size=32, lr=5e-3, num_threads=1),
        "svr": dict(max_samples=None),
        "svr-nystroem": dict(n_components=1000),
        "mvlr": {},
    }
    out = {}
    for mt in MODEL_TYPES:
        est = make_model(mt, seed=0, **params[mt])
        assert est.fit(TRAIN.X, TRAIN.Y, spec=TRAIN.spec, X_val=VAL.X, Y_val=VAL.Y) is est
        out[mt] = est
    return out


# -- target spec -------------------------------------------------------------------------------

def test_specs():
    r = rigid_spec()
    assert r.dim == 12 and r.grid == (0, 0) and r.names[:3] == ("R11", "R12", "R13") and r.names[-1] == "Tz"
    assert r.rotation_mask() == [True] * 9 + [False] * 3
    b = bezier_spec((4, 6))
    assert b.dim == 3 * 4 * 6 and b.rotation_mask() == [False] * 72 and b.names[:4] == ("c0_0_x", "c0_0_y", "c0_0_z", "c0_1_x")
    assert spec_from_info({"target_type": "bezier", "grid": [5, 5]}) == bezier_spec()
    assert make_spec("rigid", (0, 0), names=list("abcdefghijkl")).names[0] == "a"
    with pytest.raises(LayoutMismatchError):
        rigid_spec(names=["a"] * 3)
    with pytest.raises(ConfigError):
        make_spec("spline")
    with pytest.raises(ConfigError):
        make_spec("rigid", (5, 5))


# -- learning -----------------------------------------------------------------------------------

def test_lstm_learns_nonlinear_map_and_slope(fitted):
    mx, rms = rel_rmse(fitted["lstm"].predict(TEST.X))
    blind_max, blind_rms = slope_blind_oracle()  # about 0.64 / 0.42
    assert mx < 0.25 and rms < 0.15, (mx, rms)
    assert rms < 0.4 * blind_rms, (rms, blind_rms)  # it uses the within-window slope
    # the tanh head keeps rotation entries in [-1, 1]
    assert np.abs(fitted["lstm"].predict(TEST.X)[:, :9]).max() <= 1.0


def test_fnn_learns_nonlinear_map_and_slope(fitted):
    mx, rms = rel_rmse(fitted["fnn"].predict(TEST.X))
    _, blind_rms = slope_blind_oracle()
    _, lin_rms = rel_rmse(fitted["mvlr"].predict(TEST.X))  # about 0.39
    assert mx < 0.35 and rms < 0.22, (mx, rms)
    assert rms < 0.6 * blind_rms and rms < 0.6 * lin_rms, (rms, blind_rms, lin_rms)


def test_svr_and_nystroem(fitted):
    svr_max, svr_rms = rel_rmse(fitted["svr"].predict(TEST.X))
    nys_max, nys_rms = rel_rmse(fitted["svr-nystroem"].predict(TEST.X))
    _, lin_rms = rel_rmse(fitted["mvlr"].predict(TEST.X))
    assert svr_rms < 0.25 and nys_rms < 0.3, (svr_rms, nys_rms)
    assert svr_rms < 0.7 * lin_rms and nys_rms < 0.8 * lin_rms
    # the approximation stays close to the exact SVR: difference RMS < 0.15 target std
    d = fitted["svr"].predict(TEST.X) - fitted["svr-nystroem"].predict(TEST.X)
    assert float(np.sqrt(((d / _SD) ** 2).mean())) < 0.15


def test_svr_matches_scikit_learn_predictions():
    from sklearn.svm import SVR

    tr = synthetic_problem(400, target_type="rigid", seed=5)
    est = make_model("svr", max_samples=300, seed=7).fit(tr.X, tr.Y, spec=tr.spec)
    assert est.subsample_.size == 300 and np.all(np.diff(est.subsample_) > 0)
    x = ((tr.X.astype(np.float64) - est.input_mean_) / est.input_std_) 
    x = x.reshape(len(x), -1)
    y = (tr.Y - est.output_mean_) / est.output_std_
    gamma = est.training_info_["gamma"]
    assert gamma == pytest.approx(1.0 / (x.shape[1] * x[est.subsample_].var()))
    for d in (0, 4, 10):
        ref = SVR(kernel="rbf", C=1.0, epsilon=0.1, gamma=gamma).fit(x[est.subsample_], y[est.subsample_, d])
        want = ref.predict(x) * est.output_std_[d] + est.output_mean_[d]
        np.testing.assert_allclose(est.predict(tr.X)[:, d], want, rtol=1e-9, atol=1e-9 * tr.Y[:, d].std())


def test_nystroem_features_match_scikit_learn():
    from sklearn.kernel_approximation import Nystroem

    from softsense.learn.npz_predict import _rbf

    tr = synthetic_problem(300, target_type="rigid", seed=5)
    est = make_model("svr-nystroem", n_components=50, seed=3, chunk=64).fit(tr.X, tr.Y, spec=tr.spec)
    a = est.arrays_
    x = ((tr.X.astype(np.float64) - est.input_mean_) / est.input_std_) 
    x = x.reshape(len(x), -1)
    nys = Nystroem(kernel="rbf", gamma=float(a["gamma"]), n_components=50, random_state=3).fit(x)
    np.testing.assert_allclose(_rbf(x, a["components"], float(a["gamma"])) @ a["normalization"].T,
                               nys.transform(x), rtol=1e-8, atol=1e-10)
    # chunked ridge == direct ridge (scikit-learn Ridge, alpha = 1/C)
    from sklearn.linear_model import Ridge

    phi = nys.transform(x)
    y = (tr.Y - est.output_mean_) / est.output_std_
    ridge = Ridge(alpha=1.0).fit(phi, y)
    np.testing.assert_allclose(a["coef"], ridge.coef_, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(a["intercept"], ridge.intercept_, rtol=1e-6, atol=1e-8)


def test_mvlr_learns_a_linear_map_exactly():
    rng = np.random.default_rng(0)
    X = (500 + 100 * rng.standard_normal((400, 10, 12))).astype(np.float32)
    M = rng.standard_normal((120, 12)) * 1e-4
    c = rng.standard_normal(12) * 1e-2
    Y = X.reshape(400, -1).astype(np.float64) @ M + c
    est = make_model("mvlr").fit(X, Y, spec=rigid_spec())
    Xt = (500 + 100 * rng.standard_normal((50, 10, 12))).astype(np.float32)
    want = Xt.reshape(50, -1).astype(np.float64) @ M + c
    np.testing.assert_allclose(est.predict(Xt), want, rtol=0, atol=1e-9 * np.abs(want).max())


def test_bezier_targets_fnn():
    tr = synthetic_problem(1500, target_type="bezier", grid=(4, 4), seed=1)
    te = synthetic_problem(300, target_type="bezier", grid=(4, 4), seed=3)
    est = make_model("fnn", max_epochs=30, batch_size=32, lr=5e-3, num_threads=1).fit(tr.X, tr.Y, spec=tr.spec)
    assert est.output_std_[0] == 1e-12  # constant x coordinate: std floored
    err = est.predict(te.X) - te.Y
    assert np.abs(err[:, 0::3]).max() < 1e-8 and np.abs(err[:, 1::3]).max() < 1e-8  # flat x, y
    z_sd = te.Y[:, 2::3].std(0)
    assert float(np.sqrt((err[:, 2::3] ** 2).mean(0)).max() / z_sd.min()) < 0.5
    assert float(np.sqrt((err[:, 2::3] ** 2).mean())) < 0.25 * float(np.sqrt((z_sd ** 2).mean()))


# -- contract -------------------------------------------------------------------------------------

@pytest.mark.parametrize("model_type", MODEL_TYPES)
def test_contract(model_type):
    cls = type(make_model(model_type))
    with pytest.raises(TypeError):
        cls(0)  # keyword-only
    est = make_model(model_type, seed=3)
    assert est.get_params()["seed"] == 3
    assert not [k for k in vars(est) if k.endswith("_")]  # __init__ only stores
    with pytest.raises(ConfigError):
        est.predict(TEST.X[:2])
    with pytest.raises(ConfigError):
        make_model(model_type, no_such_parameter=1)


@pytest.mark.parametrize("model_type", MODEL_TYPES)
def test_wrong_input_layout_is_refused(fitted, model_type):
    est = fitted[model_type]
    with pytest.raises(LayoutMismatchError, match=r"10 samples x 12 channels; data has 10 x 8"):
        est.predict(TEST.X[:, :, :8])
    with pytest.raises(LayoutMismatchError):
        make_model(model_type).fit(TRAIN.X[:50], TRAIN.Y[:50, :9], spec=TRAIN.spec)
    with pytest.raises(ConfigError, match="NaN"):
        Y = TRAIN.Y[:50].copy()
        Y[3, 2] = np.nan
        make_model(model_type).fit(TRAIN.X[:50], Y, spec=TRAIN.spec)


def test_normalisation_attributes(fitted):
    lstm, svr = fitted["lstm"], fitted["svr"]
    flat = TRAIN.X.reshape(-1, 12).astype(np.float64)
    np.testing.assert_allclose(lstm.input_mean_, flat.mean(0))
    np.testing.assert_allclose(lstm.input_std_, flat.std(0))
    # torch models do not standardise the rotation entries (tanh head); SVR does
    assert np.all(lstm.output_mean_[:9] == 0) and np.all(lstm.output_std_[:9] == 1)
    np.testing.assert_allclose(lstm.output_std_[9:], TRAIN.Y[:, 9:].std(0))
    np.testing.assert_allclose(svr.output_std_, TRAIN.Y.std(0))


@pytest.mark.parametrize("model_type", ["lstm", "fnn"])
def test_determinism(model_type):
    tr = synthetic_problem(300, seed=11)
    kw = dict(max_epochs=3, batch_size=32, num_threads=1)
    a = make_model(model_type, seed=4, **kw).fit(tr.X, tr.Y, spec=tr.spec).state_arrays()
    b = make_model(model_type, seed=4, **kw).fit(tr.X, tr.Y, spec=tr.spec).state_arrays()
    c = make_model(model_type, seed=5, **kw).fit(tr.X, tr.Y, spec=tr.spec).state_arrays()
    assert a.keys() == b.keys()
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["head.weight"], c["head.weight"])
    # fit leaves the global torch RNG alone
    torch.manual_seed(99)
    before = torch.rand(1)
    torch.manual_seed(99)
    make_model(model_type, seed=4, **kw).fit(tr.X, tr.Y, spec=tr.spec)
    assert torch.equal(torch.rand(1), before)


def test_svr_subsample_is_seeded():
    tr = synthetic_problem(500, seed=12)
    a = make_model("svr", max_samples=100, seed=1).fit(tr.X, tr.Y, spec=tr.spec)
    b = make_model("svr", max_samples=100, seed=1).fit(tr.X, tr.Y, spec=tr.spec)
    c = make_model("svr", max_samples=100, seed=2).fit(tr.X, tr.Y, spec=tr.spec)
    assert np.array_equal(a.subsample_, b.subsample_) and not np.array_equal(a.subsample_, c.subsample_)
    np.testing.assert_array_equal(a.predict(tr.X), b.predict(tr.X))


# -- numpy forward passes (the runtime's path) --------------------------------------------------------

@pytest.mark.parametrize("model_type", ["lstm", "fnn"])
@pytest.mark.parametrize("target_type", ["rigid", "bezier"])
def test_numpy_forward_matches_torch(model_type, target_type):
    from softsense.learn.npz_predict import make_numpy_forward, numpy_forward

    tr = synthetic_problem(300, target_type=target_type, grid=(3, 4), seed=13)
    est = make_model(model_type, max_epochs=2, batch_size=32, num_threads=1).fit(tr.X, tr.Y, spec=tr.spec)
    arrays = est.state_arrays()
    want = est.predict(tr.X)
    got = numpy_forward(arrays, tr.X, model_type=model_type)
    scale = np.abs(want).max(0) + 1e-9
    assert np.abs((got - want) / scale).max() < 2e-5
    fwd = make_numpy_forward(arrays, model_type)
    one = fwd(tr.X[7])  # a single (W, C) window
    assert one.shape == (1, tr.spec.dim)
    np.testing.assert_allclose(one[0], got[7], rtol=1e-12, atol=1e-15)


def test_import_is_light():
    code = ("import sys, softsense.learn as L; from softsense.learn import make_model, rigid_spec, predict_npz;"
            "import softsense.learn.modeldir, softsense.learn.npz_predict;"
            "assert 'torch' not in sys.modules, 'torch imported'; assert 'sklearn' not in sys.modules;"
            "assert set(L.__all__) <= set(dir(L))")
    subprocess.run([sys.executable, "-c", code], check=True)
